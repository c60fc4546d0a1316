# Global localization success vs particle count (paper Fig. 5c); gbptorch/experiments/global_localization.py.
#   python train_eval.py experiment=global_localization
name: global_localization
_target_: gbptorch.experiments.global_localization.run
models: [beam, likelihood_field, gbp]
num_beams: 31
num_particles: [1000, 5000, 20000]   # success needs >= 5k particles on office (0-1 of 10 at <= 2k)
num_trials: 10
integrations: 8             # K scans integrated before the success test
success_radius: 0.3         # m
success_fraction: 0.95      # of the particle weight within success_radius
waypoints: auto
step: 0.25
turn_step_deg: 30.0
motion_noise: [0.0025, 0.0025, 0.0025, 0.0025]
cache_dir: null
