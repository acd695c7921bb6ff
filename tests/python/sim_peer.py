"""A real ROS 2 peer (rclpy, Fast DDS) that drives mcr's MuJoCo stand-in (`mcr sim`) the way the
real cell's clients do, and writes what it saw as JSON to --out.

--script lockstep (the stand-in in lock-step mode):
  20 Servo twists (+x 0.05 m/s) each with a gripper-close command, 10 joint-velocity commands
  (wrist 3 at 0.5 rad/s), then 5 twists holding NaN, all at 10 Hz. After each phase it waits
  and records the newest joint state ("q", "stamp_ns"), and saves the first image and the one
  after the twists as .npy beside --out.
--script realtime (real-time mode): one twist (+x 0.1 m/s) and nothing after it; records the
  joint state before and 1.5 s after, and the stamps of every joint state and image.
"""
import argparse
import json
import math
import os
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray

ARM = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]


def stamp_ns(h):
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


# 640x480 rgb8 frames are 900 KB: Fast DDS needs a 4 MB socket buffer for them, the profile the
# docs/real-cell.md gives a real cell's users.
PROFILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "launch_configs", "fastdds-big-buffers.xml")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--script", choices=["lockstep", "realtime"], required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = PROFILE
    os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = PROFILE
    rclpy.init()
    node = rclpy.create_node("mcr_sim_peer")
    deep = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    seen = {"joints": [], "images": [], "info": None, "first_image": None, "last_image": None, "bad_joint_names": 0}

    def on_joints(m):
        if list(m.name[:6]) != ARM or len(m.position) != 7:
            seen["bad_joint_names"] += 1
        seen["joints"].append((stamp_ns(m.header), list(m.position)))

    def on_image(m):
        seen["images"].append({"stamp_ns": stamp_ns(m.header), "frame_id": m.header.frame_id, "encoding": m.encoding,
                               "width": m.width, "height": m.height, "step": m.step})
        arr = np.frombuffer(bytes(m.data), dtype=np.uint8).reshape(m.height, m.width, 3)
        if seen["first_image"] is None:
            seen["first_image"] = arr.copy()
        seen["last_image"] = arr

    def on_info(m):
        if seen["info"] is None:
            seen["info"] = {"k": list(m.k), "frame_id": m.header.frame_id, "width": m.width, "height": m.height}

    node.create_subscription(JointState, "/joint_states", on_joints, deep)
    node.create_subscription(Image, "/camera/camera/color/image_raw", on_image, reliable)
    node.create_subscription(CameraInfo, "/camera/camera/color/camera_info", on_info, reliable)
    twist_pub = node.create_publisher(TwistStamped, "/servo_node/delta_twist_cmds", reliable)
    joint_pub = node.create_publisher(Float64MultiArray, "/forward_velocity_controller/commands", reliable)
    grip_pub = node.create_publisher(Float64MultiArray, "/gripper_position_controller/commands", reliable)

    def spin_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.005)

    # Discovery: wait for the stand-in's streams and for it to see our publishers.
    deadline = time.monotonic() + 20
    while (not seen["joints"] or seen["info"] is None or twist_pub.get_subscription_count() == 0
           or joint_pub.get_subscription_count() == 0 or grip_pub.get_subscription_count() == 0):
        if time.monotonic() > deadline:
            raise SystemExit("the stand-in's topics did not appear within 20 s")
        rclpy.spin_once(node, timeout_sec=0.05)
    spin_for(0.5)

    def twist(x, y=0.0):
        m = TwistStamped()
        m.header.frame_id = "base_link"
        m.header.stamp = node.get_clock().now().to_msg()
        m.twist.linear.x, m.twist.linear.y = x, y
        twist_pub.publish(m)

    def record(label):
        s, q = seen["joints"][-1]
        out[label] = {"stamp_ns": s, "q": q}

    out = {}
    if args.script == "lockstep":
        record("start")
        for _ in range(20):
            twist(0.05)
            grip_pub.publish(Float64MultiArray(data=[0.7929]))
            spin_for(0.1)
        spin_for(0.8)
        record("after_twists")
        np.save(args.out + ".first.npy", seen["first_image"])
        np.save(args.out + ".moved.npy", seen["last_image"])
        for _ in range(10):
            joint_pub.publish(Float64MultiArray(data=[0.0, 0.0, 0.0, 0.0, 0.0, 0.5]))
            spin_for(0.1)
        spin_for(0.8)
        record("after_joint_velocities")
        for _ in range(5):
            twist(math.nan)
            spin_for(0.1)
        spin_for(0.8)
        record("after_nan")
    else:
        record("start")
        out["sent_at_ns"] = time.time_ns()
        twist(0.1)
        spin_for(1.5)
        record("after")
        out["now_ns"] = time.time_ns()

    out["joint_stamps"] = sorted({s for s, _ in seen["joints"]})
    out["images"] = seen["images"]
    out["info"] = seen["info"]
    out["bad_joint_names"] = seen["bad_joint_names"]
    with open(args.out, "w") as f:
        json.dump(out, f)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
