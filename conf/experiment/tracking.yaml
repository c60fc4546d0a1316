# Position tracking with MCL along the office tour (paper Fig. 5a,b); gbptorch/experiments/tracking.py.
#   python train_eval.py experiment=tracking
#   python train_eval.py experiment=tracking 'experiment.num_beams=[31,61,181]' experiment.max_steps=200
name: tracking
_target_: gbptorch.experiments.tracking.run
models: [beam, likelihood_field, gbp]   # null: the `model` group's choice
num_beams: [31]                         # null: the sensor's num_beams
num_runs: 3
num_particles: 300                      # null: the filter config's
waypoints: auto                         # office tour; [[x, y], ...] for other maps
step: 0.25                              # m per step
turn_step_deg: 30.0
max_steps: 60                           # null: the whole tour (542 steps on office)
motion_noise: [0.0025, 0.0025, 0.0025, 0.0025]   # odometry corruption of the simulated run
init_std: [0.1, 0.1, 0.05]              # initial particle spread around the true pose (m, m, rad)
divergence_threshold: 1.0               # m, final error counted as divergence
cache_dir: null
