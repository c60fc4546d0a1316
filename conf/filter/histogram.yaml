# Histogram (discrete Bayes) filter over (x, y, theta) cells (gbptorch.filters.histogram).
# Every free cell is scored with the model's region likelihood at every update: use small maps
# or the likelihood-field model.
name: histogram
_target_: gbptorch.filters.histogram.HistogramFilter
cell_size: 0.25
heading_bins: 36
samples: 8
belief_threshold: 0.0
motion:
  alpha1: 0.05
  alpha2: 0.05
  alpha3: 0.05
  alpha4: 0.05
