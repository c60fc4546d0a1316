# Gaussian beam process (Plagemann et al., RSS 2007). The caster comes from the sensor; the global
# hyper-parameters are fitted by gbptorch.models.gbp_fit.fit_gbp once per map + sensor + fit settings
# and cached as JSON under cache_dir (a sweep fits each map's model once). fit.enabled=false uses
# the class defaults (round values fitted on office() with 31 beams).
name: gbp
_target_: gbptorch.models.gbp.GBPModel
samples: 16                  # S casts per particle in log_likelihood
sigma_x: [0.05, 0.05, 0.02]  # pose-sample std (m, m, rad): the model's smoothness
distance: unwrapped        # arc length along the scan: exact state-space solver (= the paper's arc for FOV <= 180 deg)
solver: auto                 # state_space wherever exact, else dense
dtype: float64
seed: 0
# Outlier-robust scoring (docs/gbp_outliers.md): each valid beam is an inlier of the joint
# Gaussian or, with probability outlier_probability, an outlier of density outlier_density
# (null: 1 / range_max). 0 is the paper's model (the class default); with the outlier processes
# of conf/sensor/laser_*.yaml (4 % short / max / random readings) it loses to the uniform model
# in the KL-D study by 2-3 orders of magnitude, so the config default is 0.05 (the sensors' rate,
# rounded up; not tuned). It uses the covariance form (slower than eps = 0's precision form).
outlier_probability: 0.05  # our simulated sensors have outliers; 0.0 = the paper
outlier_density: null
outlier_test: marginal       # marginal | loo (per-beam predictive of the classification)
cache_dir: outputs/cache
fit:
  enabled: true
  num_poses: 20
  samples: 16
  iterations: 4
  max_iter: 60
  noise_targets: mlhgp
  clearance: 0.3
  seed: 0
# Fair tuning on validation data the evaluation never sees (gbptorch/experiments/tuning.py);
# model_library.<name>.tune.enabled=true; the result is written as tuned_<name>_<B>beams.json next to results.json
tune:
  enabled: false
