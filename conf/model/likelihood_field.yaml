# Likelihood-field (end point) model, Probabilistic Robotics §6.4. The grid comes from the map.
name: likelihood_field
_target_: gbptorch.models.LikelihoodFieldModel
w_hit: 0.95
w_rand: 0.05
sigma_hit: 0.2
max_dist: 2.0
interpolation: bilinear
off_map: max_dist
# Fair tuning on validation data the evaluation never sees (gbptorch/experiments/tuning.py);
# model_library.<name>.tune.enabled=true; the result is written as tuned_<name>_<B>beams.json next to results.json
tune:
  enabled: false
