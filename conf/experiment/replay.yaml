# Replay a recorded log (CARMEN .log/.gz or a ROS bag) with a model and a filter on a map;
# gbptorch/experiments/replay.py. Writes trajectory_<model>.csv (estimate, ESS, reinitialisations,
# error vs ground truth), replay_trajectory.png, replay_<model>.png and results.json.
#   python train_eval.py experiment=replay experiment.log=path/to/run.log.gz experiment.map=build
#   python train_eval.py experiment=replay experiment.log=run.bag experiment.map=lab.yaml 'experiment.init=[1,2,0]'
# (the Intel command line is in the module docstring)
name: replay
_target_: gbptorch.experiments.replay.run
log: null                 # required: a CARMEN log or a ROS bag (.bag file, ROS 2 folder, .db3/.mcap)
log_format: auto          # auto (by suffix) | carmen | rosbag
rosbag: null              # read_rosbag arguments: scan_topic, odom_topic, pose_source, base_frame, ...
map: build                # a map_server yaml | build (from the log's scans at their poses) | config (the map group)
map_stride: 1             # map=build: scans map_offset::map_stride build the map
map_offset: 0
map_settings: null        # map=build: build_map arguments (resolution, l_free, carve_max_range, ...)
models: null              # null: the `model` group's choice; names from model_library, e.g. [likelihood_field, beam]
num_beams: null           # null: all of the log's beams; else an evenly spaced subset
num_particles: null       # null: the filter config's
odometry: auto            # auto | log (the records' odometry) | rebuilt (raw odometry of a corrected CARMEN log)
ground_truth: auto        # auto | laser (the records' laser poses) | none
range_max: null           # m; null: the log's (FLASER: 81.8); readings >= it are max-range readings
range_min: null           # m; null: the log's (CARMEN: 0)
start: 0                  # first step (index into the scans with odometry)
stride: 1                 # every stride-th scan
max_steps: null           # null: to the end of the log
init: truth               # truth (first ground-truth pose, init_std) | global | [x, y, theta]
init_std: [0.1, 0.1, 0.05]   # m, m, rad
caster: null              # null: the sensor group's caster (beam model, GBP); exact | marching | lut
cache_dir: null           # override the models' cache_dir (GBP fits)
