# Top-level config for train_eval.py. Pick groups on the command line, e.g.
#   python train_eval.py map=cluttered sensor=laser_61 experiment.num_poses=8
#   python train_eval.py experiment=kld map=cluttered
# `model` is the model an experiment uses when its `models` list is null (e.g. in a sweep over
# model=beam,gbp); `model_library` holds every model config, for experiments that compare several
# (experiment.models=[beam,gbp]); override one with e.g. model_library.beam.sigma_hit=0.1.
defaults:
  - map: office
  - sensor: laser_181
  - model: likelihood_field
  - filter: particle
  - model@model_library.uniform: uniform
  - model@model_library.beam: beam
  - model@model_library.likelihood_field: likelihood_field
  - model@model_library.gbp: gbp
  - experiment: compare
  - _self_

seed: 0          # every random number in a run comes from generators seeded with this
device: cpu      # "cuda" runs the same code on the GPU
dtype: float32   # maps, ray casting and filters
# CPU threads of torch (and Numba) per job, set at the start of each job and logged
# ("torch threads: 2 (auto: 2 cores available)"). auto: 1 per job when a parallel launcher runs the
# sweep (hydra/launcher=joblib, or GBPTORCH_PARALLEL_JOBS>1 for sweeps run by other tools), else
# the cores this process may use (affinity mask, cgroup quota, SLURM_CPUS_PER_TASK, OMP_NUM_THREADS).
# An integer >= 1 is used as given. Oversubscribed cores make filter steps 10-50x slower
# (gbptorch/threads.py).
threads: auto

hydra:
  run:
    dir: outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  callbacks:
    failed_jobs:   # lists the jobs that left an error.txt, for any launcher (gbptorch/experiments/sweeps.py)
      _target_: gbptorch.experiments.sweeps.FailedJobs
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [seed]
