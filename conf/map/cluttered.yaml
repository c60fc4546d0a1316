# Synthetic laboratory densely filled with tables and chairs (the paper's "highly cluttered" room).
_target_: gbptorch.maps.synthetic.cluttered
resolution: 0.05
seed: 0
