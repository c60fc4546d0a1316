# Most likely heteroscedastic GP vs a constant-noise GP on ray-cast scans from an uncertain heading
# (paper Fig. 3; gbptorch/experiments/hetero_fit.py): held-out NLPD per point at seeded random poses.
# The same settings and defaults as gbptorch.experiments.hetero_fit.HeteroFitConfig (tested).
#   python train_eval.py experiment=hetero_fit
#   python train_eval.py experiment=hetero_fit map=cluttered experiment.num_poses=20
name: hetero_fit
_target_: gbptorch.experiments.hetero_fit.run
num_poses: 10                      # seeded random free poses
samples: 10                        # S training scans per pose (S x B points per fit)
test_scans: 10                     # held-out scans per pose
num_beams: 31                      # null: the sensor's
sigma_x: [0.0, 0.0, 0.0872665]     # pose spread of the scans (m, m, rad): heading sigma 5 deg (the paper's)
noise_std: null                    # Gaussian range noise (m) added to the casts; null: the sensor's noise.sigma_hit
nu: 2.5                            # Matern smoothness of the range kernel
distance: unwrapped                # angular distance of both kernels: unwrapped | arc | chordal
max_iter: 20                       # heteroscedastic rounds at most (it stops when the marginal likelihood stops improving)
max_steps: 100                     # L-BFGS steps per GP fit
num_test_angles: 181               # prediction curves in the plot
band: 2.0                          # +- band sigma in the plot
clearance: 0.3                     # m from obstacles for the random poses
plot_pose: null                    # pose index to plot; null: the pose with the largest noise contrast
