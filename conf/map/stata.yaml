# MIT Stata Center basement (ROS map_server format; origin yaw 3.14 rad).
_target_: gbptorch.maps.io.load_map
path: ${oc.env:GBPTORCH_DATASETS,${hydra:runtime.cwd}/../shared/datasets}/maps/stata_basement.yaml
