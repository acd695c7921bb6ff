"""Publishes camera frames too big for DDS to reassemble (a hostile or buggy peer): --count
rgb8 Images of --width x --height on --topic, --period seconds apart, then exits. Prints "sent N"
after each, so the test can watch the node's memory while they arrive.
"""
import argparse
import time

import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--topic", default="/camera/camera/color/image_raw")
    ap.add_argument("--width", type=int, default=5000)
    ap.add_argument("--height", type=int, default=5000)
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--period", type=float, default=1.0)
    args = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("mcr_big_sample_peer")
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
    pub = node.create_publisher(Image, args.topic, qos)
    m = Image()
    m.width, m.height, m.encoding, m.step = args.width, args.height, "rgb8", args.width * 3
    m.data = bytes(args.width * args.height * 3)
    # Discovery first: the node must know this writer before its fragments mean anything.
    time.sleep(2.0)
    for i in range(args.count):
        m.header.stamp = node.get_clock().now().to_msg()
        pub.publish(m)
        print(f"sent {i + 1}", flush=True)
        end = time.monotonic() + args.period
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
