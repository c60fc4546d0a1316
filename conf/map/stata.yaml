# MIT Stata Center basement (ROS map_server format; origin yaw 3.14 rad).
_target_: gbptorch.maps.io.load_map
yaml_path: ${oc.env:GBPTORCH_DATASETS,${hydra:runtime.cwd}/../shared/datasets}/maps/stata_basement.yaml
# A pixel is an obstacle above occupancy probability 0.5 (the yaml says 0.65, which leaves the
# anti-aliased walls of these greyscale maps UNKNOWN, and rays pass through them: 18.5 % of the
# reference rays on Willow by > 1 m; benchmarks/map_semantics.py). null: the yaml's threshold.
occupied_thresh: 0.5
