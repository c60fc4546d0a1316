# A planar laser: 181 beams over 180 degrees, 10 m max range, with the physical error sources of
# Probabilistic Robotics §6.3 for the simulator.
num_beams: 181
fov: 3.141592653589793
range_min: 0.05
range_max: 10.0
# unknown cells (and the map edge) stop rays (AMCL) or pass them (default: on the maps built from
# the Intel, ACES and fr079 logs, stopping lowers the beam model's log-likelihood at the true pose,
# by 4 nats per scan on Intel; benchmarks/map_semantics.py, docs/real_data.md "Map semantics").
# The GBP decides for itself (its unknown_cells setting).
unknown_is_occupied: false
caster: marching     # exact (reference) | marching (exact to float rounding, ~14x faster) | lut (fastest, discretised)
noise:
  sigma_hit: 0.03    # Gaussian range noise (m)
  p_short: 0.02      # unexpected obstacles (exponential short readings)
  lambda_short: 0.5
  p_max: 0.01        # failures: max-range readings (reported as +Inf, REP 117)
  p_rand: 0.01       # random readings, uniform on [0, range_max]
# null: scans are simulated in the map the models use. A mapping simulates them in a richer world
# (gbptorch/world.py: unmapped objects, a misaligned map, glass panes), e.g. sensor.world={} for the
# defaults or 'sensor.world={objects: 8, glass: 3, misalignment: [0.05, 0.05, 0.01]}'
world: null
