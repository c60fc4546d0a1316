# Monte Carlo localization (gbptorch.filters.ParticleFilter); model, grid and generator are
# passed in by the experiment; num_particles may be overridden by it (global localization).
name: particle
_target_: gbptorch.filters.ParticleFilter
num_particles: 500
resampling: systematic
ess_threshold: 0.5
augmented: null        # e.g. [0.001, 0.1] for augmented-MCL injection
kld: null              # e.g. {epsilon: 0.05, z: 2.33, min_particles: 100}
clearance: 0.0
motion:                # odometry noise the filter assumes (Probabilistic Robotics Table 5.6)
  alpha1: 0.05
  alpha2: 0.05
  alpha3: 0.05
  alpha4: 0.05
