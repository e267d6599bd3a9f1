"""Score the markers a grounder published during a replay, with the offline evaluation's metrics.

    python -m lidar_grounding_ros.evaluate_bag OUT_BAG --ground-truth BAG --json OUT.json
        [--predictions-out P.json] [--topic /grounding/marker]

OUT_BAG is what ``replay --record`` wrote; BAG is the ``make_bag`` bag that was replayed. Each
recorded ADD marker is paired to its command by the cloud stamp (the marker's header is the grounded
cloud's) and the command text in the marker; two commands on one sample have the same cloud stamp,
the text tells them apart. The annotation records come from the ``/ground_truth`` markers (the loader's
own records, see lidar_grounding_ros/bags.py), the scores from ``training.metrics.evaluate_predictions``,
so the JSON has the format of ``training.evaluate``. Commands without a marker count as wrong.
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


def evaluate_bag(out_bag, ground_truth_bag, topic: str = bags.MARKER_TOPIC):
    """(evaluate JSON dict, prediction records, stats)."""
    from training.metrics import evaluate_predictions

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
    log.info("%d commands, %d paired with a marker, %d markers paired with no command", stats["commands"],
             stats["paired"], stats["unpaired_markers"])
    report(result, args.json)
    if args.predictions_out:
        write_json(predictions, args.predictions_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
