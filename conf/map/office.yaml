# Synthetic office: ~20 m x 14 m, a corridor with 8 furnished rooms (the paper's global-localization map).
_target_: gbptorch.maps.synthetic.office
resolution: 0.05
seed: 0
