# Beam (ray-cast) mixture model, Probabilistic Robotics §6.3. The caster comes from the sensor.
# learn: true replaces the weights/sigma/lambda below by EM estimates (fit_beam_model) from
# learn_poses simulated scans of the map (measured vs ray-cast ranges).
name: beam
_target_: gbptorch.models.BeamModel
w_hit: 0.8
w_short: 0.1
w_max: 0.05
w_rand: 0.05
sigma_hit: 0.2
lambda_short: 0.1
max_bin: 0.0
learn: false
learn_poses: 50
learn_iters: 200
# Fair tuning on validation data the evaluation never sees (gbptorch/experiments/tuning.py);
# model_library.<name>.tune.enabled=true; the result is written as tuned_<name>_<B>beams.json next to results.json
tune:
  enabled: false
