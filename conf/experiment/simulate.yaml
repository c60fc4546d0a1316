# Simulate scans at random free poses of the map; write results.json and a plot of map, poses, beams.
name: simulate
_target_: gbptorch.experiments.simulate.run
num_poses: 6
clearance: 0.4       # m from the nearest obstacle
