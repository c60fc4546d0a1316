# Willow Garage office (real SLAM map, ROS map_server format). Needs ../shared/datasets or
# GBPTORCH_DATASETS pointing at a folder holding maps/willow-full-0.05.yaml.
_target_: gbptorch.maps.io.load_map
path: ${oc.env:GBPTORCH_DATASETS,${hydra:runtime.cwd}/../shared/datasets}/maps/willow-full-0.05.yaml
