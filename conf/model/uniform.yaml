# The uniform baseline: every pose explains a scan equally well (log p = -B_valid log range_max).
name: uniform
_target_: gbptorch.models.UniformModel
range_max: null
