# KL-D of the pose posterior on a 3-D cell grid (paper Fig. 6); see gbptorch/experiments/kld.py.
#   python train_eval.py experiment=kld                 (office, x 0-10 m, y 0-8 m)
#   python train_eval.py experiment=kld map=cluttered
# models: names from the model library (conf/model); null uses the `model` group's choice.
# num_beams: list of beam counts in one run; null uses the sensor's num_beams.
name: kld
_target_: gbptorch.experiments.kld.run
models: [uniform, beam, likelihood_field, gbp]
num_beams: [31, 61, 181]
bounds: [0.0, 10.0, 0.0, 8.0]   # [xmin, xmax, ymin, ymax] in m; null: the whole map
cell_size: 0.5                  # m
heading_bins: 8                 # 45 degree cells
samples: 16                     # poses per cell for p(z | X)
oversample: 4                   # candidates per sample when looking for free poses
min_free_fraction: 0.25         # a cell belongs to the state space if this much of it is free
clearance: 0.0                  # m, sample / test poses keep this far from obstacles
num_true_cells: 20              # seeded subset of true cells (null: all)
test_scans: 5                   # m test scans per true cell
epsilon: 1.0e-10                # tiny value added to the empty cells of the ground truth
cache_casts: true               # keep the cells' ray casts in the run folder (resume)
cache_dir: null                 # override the models' cache_dir (GBP fits)
