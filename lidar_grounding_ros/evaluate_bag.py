"""Score the markers a grounder published during a replay, with the offline evaluation's metrics.

    python -m lidar_grounding_ros.evaluate_bag OUT_BAG --ground-truth BAG --json OUT.json
        [--predictions-out P.json] [--topic /grounding/marker]

OUT_BAG is what ``replay --record`` wrote; BAG is the ``make_bag`` bag that was replayed. Each
recorded ADD marker is paired to its command by the cloud stamp (the marker's header is the grounded
cloud's) and the command text in the marker; two commands on one sample have the same cloud stamp,
the text tells them apart. The annotation records come from the ``/ground_truth`` markers (the loader's
own records, see lidar_grounding_ros/bags.py), the scores from ``training.metrics.evaluate_predictions``,
so the JSON has the format of ``training.evaluate``. Commands without a marker count as wrong.

A scene bag (``make_bag --scene``, its ``/ground_truth`` markers carry ``sample_token`` and ``offset``) is scored
with the temporal metrics instead (``training.temporal_metrics``: per-offset AP, switch rate, track rate; the
JSON of ``training.evaluate_temporal``): each evaluated keyframe's marker is paired the same way, the per-frame
GT JSON is rebuilt from the ground-truth markers, and the markers of the hidden keyframes between evaluated
ones are left unpaired.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections import defaultdict
from pathlib import Path

from lidar_grounding_ros import bags, messages

log = logging.getLogger("lidar_grounding_ros.evaluate_bag")


def _markers(path: Path, topic: str):
    store = messages.typestore()
    for _topic, msgtype, _stamp, rawdata in bags.read_messages(path, topics={topic}):
        msg = store.deserialize_cdr(rawdata, msgtype)
        yield from (msg.markers if msgtype == "visualization_msgs/msg/MarkerArray" else [msg])


def ground_truth_records(bag: Path) -> list[tuple[tuple[int, str], dict]]:
    """[((cloud stamp ns, command), annotation record)] from a make_bag bag, in bag order."""
    records = []
    for marker in _markers(bag, bags.GROUND_TRUTH_TOPIC):
        payload = messages.marker_payload(marker)
        if "command_token" not in payload:
            raise ValueError(f"{bag}: a {bags.GROUND_TRUTH_TOPIC} marker has no command_token in its text "
                             "(was it written by lidar_grounding_ros.make_bag?)")
        record = {k: payload[k] for k in ("command_token", "command", "category", "center", "size", "yaw", "tags")}
        records.append(((messages.stamp_to_ns(marker.header.stamp), payload["command"]), record))
    if not records:
        raise ValueError(f"{bag} has no {bags.GROUND_TRUTH_TOPIC} markers")
    return records


def recorded_predictions(bag: Path, topic: str = bags.MARKER_TOPIC) -> dict[tuple[int, str], list]:
    """{(cloud stamp ns, command): [(box (7,), score), ...]} of the recorded ADD markers, in order."""
    found = defaultdict(list)
    for marker in _markers(bag, topic):
        if marker.ns != messages.GROUNDING_NS or marker.id != messages.BOX_ID or marker.action != 0:
            continue  # DELETEs and labels
        payload = messages.marker_payload(marker)
        if "command" not in payload or "score" not in payload:
            raise ValueError(f"{bag}: a {topic} marker has no score/command JSON in its text")
        found[(messages.stamp_to_ns(marker.header.stamp), payload["command"])].append(
            (messages.marker_to_box(marker), float(payload["score"])))
    return dict(found)


def pair(ground_truth, predictions) -> tuple[list[dict], list[dict], dict]:
    """(prediction records, annotation records, stats); the k-th of equal keys pairs with the k-th."""
    from training.inference import box_record

    used = defaultdict(int)
    prediction_records, annotations = [], []
    for key, record in ground_truth:
        annotations.append(record)
        candidates = predictions.get(key, [])
        if used[key] < len(candidates):
            box, score = candidates[used[key]]
            prediction_records.append(box_record(record["command_token"], box, score))
        used[key] += 1
    extra = sum(max(len(v) - used.get(k, 0), 0) for k, v in predictions.items())
    stats = {"commands": len(annotations), "paired": len(prediction_records), "unpaired_markers": extra}
    return prediction_records, annotations, stats


def temporal_ground_truth(bag: Path) -> tuple[list, dict]:
    """A scene bag's ``/ground_truth``: ([((cloud stamp ns, command), (command_token, sample_token))] in bag order,
    the per-frame GT JSON of ``training.data.temporal``)."""
    from training.data.temporal import FORMAT

    keys, commands, objects = [], {}, {}
    frames = 0
    for marker in _markers(bag, bags.GROUND_TRUTH_TOPIC):
        payload = messages.marker_payload(marker)
        missing = [k for k in ("command_token", "sample_token", "offset", "objects") if k not in payload]
        if missing:
            raise ValueError(f"{bag}: a {bags.GROUND_TRUTH_TOPIC} marker lacks {missing} (not a make_bag --scene bag)")
        token = payload["command_token"]
        keys.append(((messages.stamp_to_ns(marker.header.stamp), payload["command"]), (token, payload["sample_token"])))
        entry = commands.setdefault(token, {k: payload[k] for k in ("command_token", "command", "category", "tags",
                                                                     "instance_token")} | {"frames": []})
        entry["frames"].append({k: payload[k] for k in ("offset", "sample_token", "timestamp", "annotation_token",
                                                        "center", "size", "yaw")})
        objects[payload["sample_token"]] = payload["objects"]
        frames = max(frames, int(payload["offset"]))
    if not keys:
        raise ValueError(f"{bag} has no {bags.GROUND_TRUTH_TOPIC} markers")
    return keys, {"format": FORMAT, "frames": frames, "commands": list(commands.values()), "keyframe_objects": objects}


def is_scene_bag(bag: Path) -> bool:
    for marker in _markers(Path(bag), bags.GROUND_TRUTH_TOPIC):
        payload = messages.marker_payload(marker)
        return "sample_token" in payload and "offset" in payload
    return False


def evaluate_scene_bag(out_bag, ground_truth_bag, topic: str = bags.MARKER_TOPIC):
    """(evaluate_temporal JSON dict, prediction records keyed by command and sample token, stats)."""
    from training.inference import box_record
    from training.temporal_metrics import evaluate_temporal_predictions

    keys, gt = temporal_ground_truth(Path(ground_truth_bag))
    found = recorded_predictions(Path(out_bag), topic)
    used = defaultdict(int)
    predictions = []
    for key, (command_token, sample_token) in keys:
        candidates = found.get(key, [])
        if used[key] < len(candidates):
            box, score = candidates[used[key]]
            predictions.append({**box_record(command_token, box, score), "sample_token": sample_token})
        used[key] += 1
    extra = sum(max(len(v) - used.get(k, 0), 0) for k, v in found.items())
    stats = {"commands": len(gt["commands"]), "frames": len(keys), "paired": len(predictions),
             "unpaired_markers": extra}
    result = evaluate_temporal_predictions(predictions, gt, prediction_source=str(out_bag),
                                           annotation_source=str(ground_truth_bag))
    return result, predictions, stats


def evaluate_bag(out_bag, ground_truth_bag, topic: str = bags.MARKER_TOPIC):
    """(evaluate JSON dict, prediction records, stats); a scene bag gets :func:`evaluate_scene_bag`."""
    from training.metrics import evaluate_predictions

    if is_scene_bag(Path(ground_truth_bag)):
        return evaluate_scene_bag(out_bag, ground_truth_bag, topic)
    predictions, annotations, stats = pair(ground_truth_records(Path(ground_truth_bag)),
                                           recorded_predictions(Path(out_bag), topic))
    result = evaluate_predictions(predictions, annotations, prediction_source=str(out_bag),
                                  annotation_source=str(ground_truth_bag))
    return result, predictions, stats


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m lidar_grounding_ros.evaluate_bag", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out_bag", help="the bag `replay --record` wrote")
    parser.add_argument("--ground-truth", required=True, metavar="BAG", help="the make_bag bag that was replayed")
    parser.add_argument("--json", metavar="OUT.json", help="write the evaluation result (training.evaluate format)")
    parser.add_argument("--predictions-out", metavar="P.json", help="also write the paired predictions")
    parser.add_argument("--topic", default=bags.MARKER_TOPIC, help=f"marker topic (default {bags.MARKER_TOPIC})")
    return parser


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from training.evaluate import report
    from training.metrics import write_json

    result, predictions, stats = evaluate_bag(args.out_bag, args.ground_truth, args.topic)
    if "frames" in stats:  # a scene bag: the temporal metrics
        from training.temporal_metrics import format_temporal

        log.info("%d commands, %d of %d evaluated keyframes paired with a marker, %d markers paired with none "
                 "(hidden keyframes between evaluated ones)", stats["commands"], stats["paired"], stats["frames"],
                 stats["unpaired_markers"])
        print(format_temporal({"recorded": result}))
        if args.json:
            write_json(result, args.json)
    else:
        log.info("%d commands, %d paired with a marker, %d markers paired with no command", stats["commands"],
                 stats["paired"], stats["unpaired_markers"])
        report(result, args.json)
    if args.predictions_out:
        write_json(predictions, args.predictions_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
