# The default job: a short comparison of uniform, beam, likelihood field and GBP on the office
# (gbptorch/experiments/compare.py): MCL tracking along the office tour + a tiny KL-D study.
#   python train_eval.py                                   (= experiment=compare, ~1-2 min on 2 cores)
#   python train_eval.py experiment.num_runs=5 experiment.max_steps=80 experiment.kld=null
name: compare
_target_: gbptorch.experiments.compare.run
models: [uniform, beam, likelihood_field, gbp]   # names from the model library; null: the `model` group's choice
num_beams: 31                           # null: the sensor's num_beams
num_runs: 3
num_particles: 300                      # null: the filter config's
waypoints: auto                         # office tour; [[x, y], ...] for other maps
step: 0.25                              # m per step
turn_step_deg: 30.0
max_steps: 40
motion_noise: [0.0025, 0.0025, 0.0025, 0.0025]   # odometry corruption of the simulated run
init_std: [0.1, 0.1, 0.05]              # initial particle spread around the true pose (m, m, rad)
divergence_threshold: 1.0               # m, final error counted as divergence
kld:                                    # tiny KL-D study (gbptorch/experiments/kld.py); null: skip it
  bounds: [0.0, 10.0, 0.0, 8.0]         # [xmin, xmax, ymin, ymax] in m; null: the whole map
  cell_size: 0.5                        # m
  heading_bins: 8                       # 45 degree cells
  samples: 16                           # poses per cell for p(z | X)
  num_true_cells: 20                    # seeded subset of true cells
  test_scans: 5                         # test scans per true cell
cache_dir: null
