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
  - experiment: simulate
  - _self_

seed: 0          # every random number in a run comes from generators seeded with this
device: cpu      # "cuda" runs the same code on the GPU
dtype: float32   # maps, ray casting and filters

hydra:
  run:
    dir: outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [seed]
