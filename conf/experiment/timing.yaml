# Run time vs problem size (paper Fig. 4; gbptorch/experiments/timing.py): (1) a full filter
# iteration (simulate, predict, build + evaluate) vs particles per model; (2) the GBP likelihood
# vs the number of training points S x B per solver (the paper's full S*B GP, the replicate-
# reduced dense solvers, the O(B) state-space solver).   python train_eval.py experiment=timing
name: timing
_target_: gbptorch.experiments.timing.run
models: [beam, likelihood_field, gbp]   # [] skips the filter part
num_beams: 31
num_particles: [100, 300, 1000, 3000]
repeats: 3
warmup: 1
likelihood:                         # null skips the solver part
  solvers: [full, covariance, precision, state_space]   # no banded solver exists; state_space is the linear one
  beams: [31, 61, 121, 241, 481]    # B; problem size S x B
  samples: 16                       # S casts per particle
  particles: 100                    # particles per timed call
  full_particles: 2                 # of those, scored by the full S*B GP (its cost is P x (S*B)^3)
  repeats: 5                        # the minimum is reported
  warmup: 1
  full_max_points: 2000             # skip the O((S*B)^3) full GP above this many training points (logged)
  reference: covariance             # max_rel_diff of every solver's log-likelihoods to this one's
  model: {}                         # GBPModel arguments (hyper-parameters; default: the class defaults)
cache_dir: null
