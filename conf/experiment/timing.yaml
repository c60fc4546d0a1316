# Run time of a full iteration (simulate, predict, build + evaluate) vs particles (paper Fig. 4);
# gbptorch/experiments/timing.py.   python train_eval.py experiment=timing
name: timing
_target_: gbptorch.experiments.timing.run
models: [beam, likelihood_field, gbp]
num_beams: 31
num_particles: [100, 300, 1000, 3000]
repeats: 3
warmup: 1
cache_dir: null
