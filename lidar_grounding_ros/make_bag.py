"""Write a rosbag2 of Talk2Car commands on a nuScenes dataroot, for replaying to the grounder node.

    python -m lidar_grounding_ros.make_bag --dataroot D [--version V] --commands F --out BAG
        [--limit N] [--storage mcap|sqlite3] [--period 1.0] [--command-lead 0.2] [--no-images]

Samples come from the offline loader (training.data.nuscenes.Talk2CarDataset, with the front-camera filter
off so the bag holds the FULL sweep), so boxes, points and calibration are exactly what the offline
evaluation sees. Works for the real nuScenes + Talk2Car and for the embedded dataroot of
``python -m training.sim``. Topics and the ground-truth convention: lidar_grounding_ros/bags.py.

Each command gets a slot of ``--period`` seconds of bag time: the command first, the camera data
(camera_info, extrinsic, image) half a ``--command-lead`` later, the cloud ``--command-lead`` seconds
after the command (so a node has command and camera state before the cloud), then the ground truth.
Choose a period longer than the model's latency. No ROS install is needed.

``--scene [--frames K]`` writes a scene bag instead (the temporal benchmark, ``training.evaluate_temporal``): per
command one pass through its scene, every keyframe from the command's to its K-th evaluated one (one
``--period`` slot each, the command in the first), with ``/odom`` from the ego poses, the pass's
``/LIDAR_TOP/lidar_to_base`` and ``/ground_truth`` on the evaluated keyframes. A node holds one standing command,
so the commands of a scene take turns: each pass is one command's track.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidar_grounding_ros import bags, messages
from lidar_grounding_ros.pointcloud2 import DEFAULT_FIELDS, array_to_cloud

log = logging.getLogger("lidar_grounding_ros.make_bag")
GROUND_TRUTH_COLOR = (1.0, 0.85, 0.0, 0.5)  # translucent yellow, as the offline visualiser's GT


def message_writer(writer, store, summary: dict):
    """``write(topic, msgtype, msg, stamp_ns)`` into an open bag: one connection per topic, messages counted per
    topic in ``summary["messages"]``."""
    connections = {}

    def write(topic, msgtype, msg, stamp_ns):
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
        writer.write(connections[topic], stamp_ns, store.serialize_cdr(msg, msgtype))
        summary["messages"][topic] = summary["messages"].get(topic, 0) + 1

    return write


def static_lidar_to_camera(nusc, lidar_token: str, cam_token: str) -> np.ndarray:
    """LiDAR -> ego -> camera from the two calibrated_sensor records (no ego motion between them)."""
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    def calibration(token):
        return nusc.get("calibrated_sensor", nusc.get("sample_data", token)["calibrated_sensor_token"])

    lidar, cam = calibration(lidar_token), calibration(cam_token)
    ego_from_lidar = transform_matrix(lidar["translation"], Quaternion(lidar["rotation"]))
    cam_from_ego = transform_matrix(cam["translation"], Quaternion(cam["rotation"]), inverse=True)
    return cam_from_ego @ ego_from_lidar


def _image_size(dataset, index: int, sample) -> tuple[int, int]:
    """CAM_FRONT (width, height): the sample_data record, else the decoded image, else the JPEG header."""
    from PIL import Image

    record = dataset.nusc.get("sample_data", sample.cam_token)
    if record.get("width") and record.get("height"):
        return int(record["width"]), int(record["height"])
    if sample.image is not None:
        return sample.image.shape[1], sample.image.shape[0]
    with Image.open(dataset.image_path(index)) as image:
        return image.size


def make_bag(dataroot, commands, out, version=None, limit=None, storage="mcap", period=1.0, command_lead=0.2,
             images=True, progress=True) -> dict:
    """Write the bag; returns a summary {commands, messages per topic, lidar_to_camera (16 floats)}."""
    from training.data.nuscenes import Talk2CarDataset
    from training.inference import annotation_record

    if period <= command_lead or command_lead <= 0:
        raise ValueError(f"need 0 < command_lead ({command_lead}) < period ({period})")
    dataset = Talk2CarDataset(dataroot, commands, version=version, front_camera_filter=False, load_image=images)
    count = len(dataset) if limit is None else min(int(limit), len(dataset))
    if count == 0:
        raise ValueError(f"no usable command in {commands} (dataset dropped {dataset.dropped} without a class)")
    store, types = messages.typestore(), messages.rosbags_types()
    summary = {"commands": count, "messages": {}, "dropped_commands": dataset.dropped}
    with bags.open_writer(Path(out), storage) as writer:
        write = message_writer(writer, store, summary)

        first_sample = dataset[0]
        start = int(first_sample.timestamp) * 1000
        extrinsic = static_lidar_to_camera(dataset.nusc, first_sample.lidar_token, first_sample.cam_token)
        writer.set_custom_data(bags.EXTRINSIC_KEY, json.dumps(extrinsic.ravel().tolist()))
        summary["lidar_to_camera"] = extrinsic.ravel().tolist()
        for index in tqdm(range(count), desc="make_bag", unit="cmd", disable=not progress):
            sample = first_sample if index == 0 else dataset[index]
            slot = start + int(round(index * period * 1e9))
            at_cloud = slot + int(round(command_lead * 1e9))
            at_camera = slot + int(round(command_lead * 0.5e9))  # camera state well before the cloud
            lidar_stamp = int(sample.timestamp) * 1000
            cam_stamp = int(dataset.nusc.get("sample_data", sample.cam_token)["timestamp"]) * 1000
            cam_header = messages.make_header(types, cam_stamp, bags.CAMERA_FRAME)
            lidar_header = messages.make_header(types, lidar_stamp, bags.LIDAR_FRAME)
            width, height = _image_size(dataset, index, sample)
            write(bags.COMMAND_TOPIC, "std_msgs/msg/String", messages.string_msg(types, sample.command), slot)
            write(bags.CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo",
                  messages.camera_info_msg(types, cam_header, sample.cam_intrinsic, width, height), at_camera)
            write(bags.EXTRINSIC_TOPIC, "std_msgs/msg/Float64MultiArray",
                  messages.matrix_msg(types, sample.lidar2cam), at_camera)
            if images and sample.image is not None:
                write(bags.IMAGE_TOPIC, "sensor_msgs/msg/Image", messages.image_msg(types, cam_header, sample.image),
                      at_camera + 1)
            write(bags.LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2",
                  array_to_cloud(sample.points[:, :len(DEFAULT_FIELDS)], lidar_header, DEFAULT_FIELDS, types=types),
                  at_cloud)
            record = annotation_record(sample)
            r, g, b, a = GROUND_TRUTH_COLOR
            write(bags.GROUND_TRUTH_TOPIC, "visualization_msgs/msg/Marker",
                  messages.box_marker(types, lidar_header, dataset.boxes[index], 1.0, sample.command,
                                      ns=messages.GROUND_TRUTH_NS, marker_id=index, extra=record,
                                      color=types.ColorRGBA(r=r, g=g, b=b, a=a)), at_cloud + 1)
    return summary


def make_scene_bag(dataroot, commands, out, version=None, limit=None, storage="mcap", period=1.0, command_lead=0.2,
                   images=True, frames=None, progress=True) -> dict:
    """The scene bag of lidar_grounding_ros/bags.py: per command one pass through its scene (every keyframe from
    the command's to its last evaluated one, ``training.data.temporal``), one ``period`` slot per keyframe;
    returns a summary {commands, keyframes, messages per topic, lidar_to_camera, lidar_to_base}."""
    from models.tracking import pose_matrix
    from training.data.nuscenes import Talk2CarDataset, read_image
    from training.data.temporal import DEFAULT_FRAMES, keyframe_objects, temporal_commands
    from training.inference import box_record

    if period <= command_lead or command_lead <= 0:
        raise ValueError(f"need 0 < command_lead ({command_lead}) < period ({period})")
    frames = DEFAULT_FRAMES if frames is None else int(frames)
    dataset = Talk2CarDataset(dataroot, commands, version=version, front_camera_filter=False)
    count = len(dataset) if limit is None else min(int(limit), len(dataset))
    if count == 0:
        raise ValueError(f"no usable command in {commands} (dataset dropped {dataset.dropped} without a class)")
    nusc = dataset.nusc
    passes = temporal_commands(dataset, frames, range(count))
    store, types = messages.typestore(), messages.rosbags_types()
    summary = {"commands": count, "keyframes": sum(len(p.sequence) for p in passes), "messages": {},
               "dropped_commands": dataset.dropped, "frames": frames}
    objects_of: dict = {}

    def lidar_to_base_of(sample_token):
        sd = nusc.get("sample_data", dataset.keyframe_of_sample(sample_token).lidar_token)
        calibration = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        return sd, pose_matrix(calibration["translation"], calibration["rotation"])

    with bags.open_writer(Path(out), storage) as writer:
        write = message_writer(writer, store, summary)

        first = dataset.keyframe(0)
        start = int(first.timestamp) * 1000
        extrinsic = static_lidar_to_camera(nusc, first.lidar_token, first.cam_token)
        writer.set_custom_data(bags.EXTRINSIC_KEY, json.dumps(extrinsic.ravel().tolist()))
        summary["lidar_to_camera"] = extrinsic.ravel().tolist()
        summary["lidar_to_base"] = lidar_to_base_of(first.sample_token)[1].ravel().tolist()
        writer.set_custom_data(bags.LIDAR_TO_BASE_KEY, json.dumps(summary["lidar_to_base"]))
        writer.set_custom_data(bags.SCENE_FRAMES_KEY, str(frames))
        slot_index, gt_id = 0, 0
        r, g, b, a = GROUND_TRUTH_COLOR
        for tc in tqdm(passes, desc="make_bag --scene", unit="cmd", disable=not progress):
            for position, frame in enumerate(tc.sequence):
                slot = start + int(round(slot_index * period * 1e9))
                slot_index += 1
                at_cloud = slot + int(round(command_lead * 1e9))
                at_camera = slot + int(round(command_lead * 0.5e9))
                key = dataset.keyframe_of_sample(frame.sample_token)
                lidar_sd, lidar_to_base = lidar_to_base_of(frame.sample_token)
                lidar_stamp = int(key.timestamp) * 1000
                cam_stamp = int(nusc.get("sample_data", key.cam_token)["timestamp"]) * 1000
                lidar_header = messages.make_header(types, lidar_stamp, bags.LIDAR_FRAME)
                cam_header = messages.make_header(types, cam_stamp, bags.CAMERA_FRAME)
                if position == 0:  # a new pass: its log's LiDAR -> ego, then the command (a new track)
                    write(bags.LIDAR_TO_BASE_TOPIC, "std_msgs/msg/Float64MultiArray",
                          messages.matrix_msg(types, lidar_to_base), slot)
                    write(bags.COMMAND_TOPIC, "std_msgs/msg/String", messages.string_msg(types, tc.command), slot + 1)
                ego = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
                write(bags.ODOM_TOPIC, "nav_msgs/msg/Odometry",
                      messages.odometry_msg(types, messages.make_header(types, lidar_stamp, bags.ODOM_FRAME),
                                            bags.BASE_FRAME, ego["translation"], ego["rotation"]), at_camera)
                write(bags.CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo",
                      messages.camera_info_msg(types, cam_header, key.cam_intrinsic, *key.image_size), at_camera)
                write(bags.EXTRINSIC_TOPIC, "std_msgs/msg/Float64MultiArray",
                      messages.matrix_msg(types, key.lidar2cam), at_camera)
                if images and key.image_path.is_file():
                    write(bags.IMAGE_TOPIC, "sensor_msgs/msg/Image",
                          messages.image_msg(types, cam_header, read_image(key.image_path, key.cam_token)),
                          at_camera + 1)
                write(bags.LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2",
                      array_to_cloud(dataset.points_of(key)[:, :len(DEFAULT_FIELDS)], lidar_header, DEFAULT_FIELDS,
                                     types=types), at_cloud)
                if frame.offset is None:
                    continue
                if frame.sample_token not in objects_of:
                    objects_of[frame.sample_token] = keyframe_objects(dataset, frame.sample_token)
                geometry = box_record(tc.command_token, frame.box)
                record = {"command_token": tc.command_token, "command": tc.command, "category": tc.category,
                          **{k: geometry[k] for k in ("center", "size", "yaw")}, "tags": list(tc.tags),
                          "sample_token": frame.sample_token, "offset": frame.offset, "timestamp": frame.timestamp,
                          "instance_token": tc.instance_token, "annotation_token": frame.annotation_token,
                          "objects": objects_of[frame.sample_token]}
                write(bags.GROUND_TRUTH_TOPIC, "visualization_msgs/msg/Marker",
                      messages.box_marker(types, lidar_header, frame.box, 1.0, tc.command,
                                          ns=messages.GROUND_TRUTH_NS, marker_id=gt_id, extra=record,
                                          color=types.ColorRGBA(r=r, g=g, b=b, a=a)), at_cloud + 1)
                gt_id += 1
    return summary


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m lidar_grounding_ros.make_bag", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", required=True, help="nuScenes-format dataroot (real or embedded)")
    parser.add_argument("--version", help="table version (default: the single v1.0-* folder)")
    parser.add_argument("--commands", required=True, help="Talk2Car v1.1 command file on that dataroot")
    parser.add_argument("--out", required=True, help="output bag directory (must not exist)")
    parser.add_argument("--limit", type=int, help="only the first N usable commands")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage")
    parser.add_argument("--period", type=float, default=1.0, help="bag seconds per command (default 1.0)")
    parser.add_argument("--command-lead", type=float, default=0.2,
                        help="seconds between a slot's command and its cloud (default 0.2)")
    parser.add_argument("--no-images", action="store_true", help="leave out /CAM_FRONT/image_raw (smaller bags)")
    parser.add_argument("--scene", action="store_true",
                        help="a scene bag for the temporal benchmark: per command a pass through the following "
                             "keyframes of its scene, with /odom and per-frame /ground_truth (bags.py)")
    parser.add_argument("--frames", type=int, default=None,
                        help="with --scene: evaluated later keyframes per command (default 6, as evaluate_temporal)")
    return parser


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from training.cli import BadInput

    if args.frames is not None and not args.scene:
        raise BadInput("--frames needs --scene")
    if args.frames is not None and args.frames < 0:
        raise BadInput(f"--frames must be >= 0, got {args.frames}")
    options = dict(version=args.version, limit=args.limit, storage=args.storage, period=args.period,
                   command_lead=args.command_lead, images=not args.no_images)
    try:
        if args.scene:
            summary = make_scene_bag(args.dataroot, args.commands, args.out, frames=args.frames, **options)
        else:
            summary = make_bag(args.dataroot, args.commands, args.out, **options)
    except KeyError as e:  # a dataroot without a record the loader needs
        raise BadInput(f"{args.dataroot}: missing {e}") from e
    log.info("wrote %s: %d commands%s; %s", args.out, summary["commands"],
             f" ({summary['keyframes']} keyframes)" if args.scene else "",
             ", ".join(f"{t} {n}" for t, n in sorted(summary["messages"].items())))
    if args.scene:
        print("lidar_to_base (static LiDAR -> ego of the first pass, row-major; also in the bag metadata):")
        print(json.dumps(summary["lidar_to_base"]))
    print("lidar_to_camera (static LiDAR -> CAM_FRONT, row-major; also in the bag metadata):")
    print(json.dumps(summary["lidar_to_camera"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
