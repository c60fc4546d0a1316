# Top-level config for train_eval.py. Pick groups on the command line, e.g.
#   python train_eval.py map=cluttered sensor=laser_61 experiment.num_poses=8
defaults:
  - map: office
  - sensor: laser_181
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
