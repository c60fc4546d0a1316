# The uniform baseline: every pose explains a scan equally well (log p = -B_valid log z_max).
name: uniform
_target_: gbptorch.models.UniformModel
max_range: null
