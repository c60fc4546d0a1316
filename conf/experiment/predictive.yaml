# The GBP's predictive distribution of the range over the beam angle at one pose (paper Fig. 1;
# gbptorch/experiments/predictive.py): mean and +-2 sigma band on a dense angle grid from the
# local model's casts, the casts and a simulated scan overlaid; held-out log density and band
# coverage of simulated scans. The same settings and defaults as
# gbptorch.experiments.predictive.PredictiveConfig (tests/test_experiment_predictive.py checks it).
#   python train_eval.py experiment=predictive
#   python train_eval.py experiment=predictive experiment.pose=null experiment.num_beams=61
name: predictive
_target_: gbptorch.experiments.predictive.run
models: gbp                       # GBP configs from the model library (a name, a list or a mapping)
pose: [3.0, 7.0, 0.3]             # x, y, theta (m, m, rad) in free space (office: the corridor); null: a seeded random free pose
clearance: 0.5                    # m, for the random pose
sigma_x: [0.0, 0.0, 0.0872665]    # pose spread of the local model: position known, heading +-5 deg (the paper's); null: the model's
samples: 32                       # S casts the local model is built from; null: the model's
num_beams: 31                     # training beams; null: the sensor's
num_test_angles: 361              # dense prediction grid over the field of view
test_scans: 20                    # held-out simulated scans at poses drawn like the casts
band: 2.0                         # +- band sigma
cache_dir: null                   # override the models' cache_dir (GBP fits)
