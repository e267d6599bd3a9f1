"""Publish one command to the grounder from a terminal.

    python -m lidar_grounding_ros.say "park behind the white truck on the right" [--topic /command]
    python -m lidar_grounding_ros.say ""          # stop grounding (the node DELETEs its marker)

The message is reliable + transient-local (depth 1), like the node's subscription, so a node that
starts later still receives it while this process lives: it waits for a subscriber (``--wait``
seconds, default 5) and then keeps the command available for ``--hold`` seconds. With a ROS install
the equivalent is below; the durability flag is required: the node's transient-local subscription
does not match ros2 topic pub's default volatile publisher (DDS reports incompatible QoS, nothing
arrives):

    ros2 topic pub --once --keep-alive 5 --qos-durability transient_local --qos-reliability reliable \\
        /command std_msgs/msg/String "{data: 'park behind the white truck on the right'}"
"""
from __future__ import annotations

import argparse
import sys
import time

from lidar_grounding_ros.dds import ensure_ros_env


def say(text: str, topic: str = "/command", wait: float = 5.0, hold: float = 1.0) -> int:
    """Publish ``text``; returns the number of subscribers it was delivered to (as matched)."""
    ensure_ros_env()
    import rclpy

    from lidar_grounding_ros.messages import rclpy_types
    from lidar_grounding_ros.qos import COMMAND_QOS

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("say", context=context)
    try:
        publisher = node.create_publisher(rclpy_types().String, topic, COMMAND_QOS)
        publisher.publish(rclpy_types().String(data=text))
        deadline = time.monotonic() + wait
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        matched = publisher.get_subscription_count()
        time.sleep(hold)  # a transient-local sample lives as long as its publisher
        return matched
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lidar_grounding_ros.say", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("text", help='the command ("" stops grounding)')
    parser.add_argument("--topic", default="/command", help="command topic (default /command)")
    parser.add_argument("--wait", type=float, default=5.0, help="seconds to wait for a subscriber (default 5)")
    parser.add_argument("--hold", type=float, default=1.0,
                        help="seconds to keep the command for late subscribers after that (default 1)")
    args = parser.parse_args(argv)
    matched = say(args.text, args.topic, args.wait, args.hold)
    if matched == 0:
        from training.cli import Failure

        raise Failure(f"no subscriber on {args.topic} within {args.wait:.0f} s; nobody heard the command")
    print(f"say: published {args.text!r} on {args.topic} ({matched} subscriber(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
