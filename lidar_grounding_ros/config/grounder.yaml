# Parameters of the grounder node, each with its default (lidar_grounding_ros/node.py, PARAMETERS):
#
#   grounder --ros-args --params-file grounder.yaml -p model_path:=runs/mssg/model
#
# Copy this file, change what you need, and pass it with --params-file; a -p after it overrides it.
# Installed as share/lidar_grounding_ros/config/grounder.yaml (colcon) and beside the package
# (python -m lidar_grounding_ros.config_files params prints its path).
# The key /** applies the file to the node whatever its name (-r __node:=grounder_front); write
# grounder: (the node's default name) instead to target one node.
# (read-only): read once at start-up; a set while running is refused, restart the node.
# (run-time): applied when set while the node runs (ros2 param set /grounder min_score 0.3).
# A parameter without a default is commented out: uncomment it to set it. Types are strict: a
# double needs its decimal point (1.0, not 1).
/**:
  ros__parameters:
    # (read-only) checkpoint directory (config.json + model.safetensors); with backend onnxruntime /
    # openvino also an exported folder (python -m training.export); empty: the node refuses to
    # start, so set it here or with -p model_path:=...
    model_path: ""
    # (read-only) torch device of the model (cpu, cuda, cuda:1, ...)
    device: "cpu"
    # (read-only) inference engine: torch | onnxruntime | openvino (CPU; a checkpoint is exported
    # once into MODEL.export-<format>/ beside it)
    backend: "torch"
    # (run-time) a box scoring below it is withdrawn: DELETE instead of the box
    min_score: 0.0
    # (run-time) s: the Image nearest in time to a cloud is used when at most this far from it
    # (image-branch checkpoints)
    image_sync_tolerance: 0.05
    # (run-time) no default. 16 floats, row-major rigid 4x4 LiDAR -> CAM_FRONT (front-camera filter,
    # image branch); the lidar_to_camera topic overrides it, a set replaces the topic's last value.
    # Example: nuScenes n015 (scene of the demo sweep), LIDAR_TOP -> CAM_FRONT.
    # lidar_to_camera: [0.99997026, 0.00340737, 0.00692074, 0.01687305, 0.00685271, 0.01958963, -0.99978465, -0.32902390, -0.00354221, 0.99980229, 0.01956570, -0.42922217, 0.0, 0.0, 0.0, 1.0]
    # (run-time) a cloud with more points (after filtering) is subsampled evenly
    max_points: 300000
    # (read-only) PointCloud2 fields read, in the model's channel order (missing ones are zeros).
    # Quoted: rcl reads a bare y as a boolean.
    fields: ["x", "y", "z", "intensity", "ring"]
    # (read-only) CPU threads of the backend (0: its default)
    num_threads: 0
    # (run-time) s between the log lines counting dropped messages
    drop_report_period: 10.0
    # (run-time) track the standing command: the previous box, moved by the ego motion, is a prior
    # on the next cloud's heatmap (false: every cloud afresh)
    track: true
    # (run-time) m: sigma of the tracking prior around the predicted box centre (grows with the time
    # between clouds; wider without odometry)
    track_radius_m: 3.0
    # (run-time) logit bonus of the tracking prior at the predicted centre
    track_weight: 6.0
    # (run-time) the tracked object's own score below it: the track is given up and the best box of
    # the cloud taken (re-acquire)
    reacquire_score: 0.005
    # (run-time) no default. 16 floats, row-major rigid 4x4 LiDAR -> odometry child (base) frame, for
    # the ego motion from odom; the lidar_to_base topic overrides it; unset: no ego motion.
    # Example: nuScenes n015 (scene of the demo sweep), LIDAR_TOP -> ego.
    # lidar_to_base: [0.00203327, 0.99970406, 0.02424172, 0.94371301, -0.99998051, 0.00217566, -0.00584864, 0.0, -0.00589965, -0.02422936, 0.99968904, 1.84022999, 0.0, 0.0, 0.0, 1.0]
    # (run-time) s: the odom pose nearest in time to a cloud is used when at most this far from it
    odom_sync_tolerance: 0.1
