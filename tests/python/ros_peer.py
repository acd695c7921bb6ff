"""A real ROS 2 peer (rclpy, Fast DDS) for mcr's node tests: plays the RealSense and the UR
driver, listens to mcr's commands, and injects faults on a timeline.

It publishes a fixed 640x480 rgb8 frame at 30 Hz on the camera topic and a fixed JointState at
500 Hz with the joints in a shuffled order, subscribes to the command and gripper topics, and
writes every received command (with its receive time, seconds since start) as JSON to --out.

Faults (seconds since start): --no-images FROM TO stops the camera; --nan-joints FROM TO puts
NaN into one joint; --bad-encoding FROM TO sends mono16 frames; --frozen-stamps FROM TO keeps
republishing the frame with the stamp it had at FROM (a frozen driver); --future-stamp AT sends
one frame stamped an hour ahead; --frozen-joints FROM TO republishes the joint state it had at
FROM (same stamp, same positions) at 100 Hz, as a relay of a cached state would;
--gripper-state-topic T publishes the knuckle on T at 50 Hz, as the Robotiq driver under its own
controller manager does, and not in the arm's joint states; --no-gripper FROM TO stops it. Prints
"started" when its clock starts, so the test can time signals against the same timeline. SIGTERM
ends it before --duration (its output is written all the same).
"""
import argparse
import json
import math
import signal
import time

import numpy as np
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from geometry_msgs.msg import PoseStamped, TwistStamped
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Float64MultiArray

JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
SHUFFLE = [2, 0, 5, 1, 4, 3]


def frame():
    y, x = np.mgrid[0:480, 0:640]
    img = np.stack([(x * 255) // 640, (y * 255) // 480, ((x // 32 + y // 32) % 2) * 200], axis=-1)
    return img.astype(np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--image-topic", default="/camera/camera/color/image_raw")
    ap.add_argument("--joints-topic", default="/joint_states")
    ap.add_argument("--cmd-topic", default="/servo_node/delta_twist_cmds")
    ap.add_argument("--gripper-topic", default="/gripper_position_controller/commands")
    ap.add_argument("--joints", type=float, nargs=6, required=True)
    ap.add_argument("--knuckle", type=float, default=0.2)
    ap.add_argument("--no-images", type=float, nargs=2, default=[-1, -1])
    ap.add_argument("--nan-joints", type=float, nargs=2, default=[-1, -1])
    ap.add_argument("--bad-encoding", type=float, nargs=2, default=[-1, -1])
    ap.add_argument("--frozen-stamps", type=float, nargs=2, default=[-1, -1])
    ap.add_argument("--future-stamp", type=float, default=-1)
    ap.add_argument("--frozen-joints", type=float, nargs=2, default=[-1, -1])
    ap.add_argument("--gripper-state-topic", default=None)
    ap.add_argument("--no-gripper", type=float, nargs=2, default=[-1, -1])
    # Also publish each frame as image_transport's compressed_image_transport does (JPEG on
    # <image-topic>/compressed), and write the JPEG's bytes to this file.
    ap.add_argument("--jpeg", default=None)
    # Keep the first few messages on this topic (sensor_msgs/Image 32FC1: an encoder host's
    # features), as floats.
    ap.add_argument("--features-topic", default=None)
    args = ap.parse_args()

    img = frame()
    rclpy.init()
    node = rclpy.create_node("mcr_test_peer")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    image_pub = node.create_publisher(Image, args.image_topic, reliable)
    joint_pub = node.create_publisher(JointState, args.joints_topic, reliable)
    received = {"commands": [], "gripper": []}
    t0 = time.monotonic()
    print("started", flush=True)

    def on_twist(m):
        t = m.twist
        received["commands"].append({"t": time.monotonic() - t0, "frame_id": m.header.frame_id,
                                     "stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                                     "linear": [t.linear.x, t.linear.y, t.linear.z],
                                     "angular": [t.angular.x, t.angular.y, t.angular.z]})

    def on_gripper(m):
        received["gripper"].append({"t": time.monotonic() - t0, "data": list(m.data)})

    node.create_subscription(TwistStamped, args.cmd_topic, on_twist, reliable)
    node.create_subscription(Float64MultiArray, args.gripper_topic, on_gripper, reliable)
    if args.features_topic:
        received["features"] = []

        def on_features(m):
            if len(received["features"]) < 5:
                received["features"].append({"frame_id": m.header.frame_id,
                                             "data": np.frombuffer(bytes(m.data), dtype="<f4").tolist()})

        best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
        node.create_subscription(Image, args.features_topic, on_features, best_effort)

    good = Image(height=480, width=640, encoding="rgb8", step=640 * 3, data=img.tobytes())
    good.header.frame_id = "camera_color_optical_frame"
    bad = Image(height=480, width=640, encoding="mono16", step=640 * 2, data=bytes(640 * 480 * 2))
    within = lambda t, w: w[0] <= t < w[1]
    frozen = {}
    future_sent = [False]

    if args.jpeg:
        import io

        from PIL import Image as Pil

        buf = io.BytesIO()
        Pil.fromarray(img).save(buf, format="JPEG", quality=90)
        with open(args.jpeg, "wb") as f:
            f.write(buf.getvalue())
        jpeg = CompressedImage(format="rgb8; jpeg compressed bgr8", data=buf.getvalue())
        jpeg.header.frame_id = good.header.frame_id
        jpeg_pub = node.create_publisher(CompressedImage, args.image_topic + "/compressed", reliable)

    def publish_image():
        t = time.monotonic() - t0
        if within(t, args.no_images):
            return
        m = bad if within(t, args.bad_encoding) else good
        m.header.stamp = node.get_clock().now().to_msg()
        if within(t, args.frozen_stamps):
            m.header.stamp = frozen.setdefault("stamp", m.header.stamp)
        if args.future_stamp >= 0 and t >= args.future_stamp and not future_sent[0]:
            future_sent[0] = True
            m.header.stamp.sec += 3600
        image_pub.publish(m)
        if args.jpeg:
            jpeg.header.stamp = m.header.stamp
            jpeg_pub.publish(jpeg)

    joint_calls = [0]

    def publish_joints():
        t = time.monotonic() - t0
        joint_calls[0] += 1
        if within(t, args.frozen_joints):
            # A relay republishing one cached state at 100 Hz: same stamp, same positions.
            if joint_calls[0] % 5 == 0:
                joint_pub.publish(frozen["joints"])
            return
        q = list(args.joints)
        if within(t, args.nan_joints):
            q[2] = math.nan
        m = JointState()
        m.header.stamp = node.get_clock().now().to_msg()
        m.name = [JOINTS[i] for i in SHUFFLE]
        m.position = [q[i] for i in SHUFFLE]
        if not args.gripper_state_topic:
            m.name.append("robotiq_85_left_knuckle_joint")
            m.position.append(args.knuckle)
        frozen["joints"] = m
        joint_pub.publish(m)

    def publish_gripper():
        if within(time.monotonic() - t0, args.no_gripper):
            return
        m = JointState()
        m.header.stamp = node.get_clock().now().to_msg()
        # The Robotiq driver's own state: the knuckle beside a mimic joint.
        m.name = ["robotiq_85_right_knuckle_joint", "robotiq_85_left_knuckle_joint"]
        m.position = [-args.knuckle, args.knuckle]
        gripper_state_pub.publish(m)

    node.create_timer(1 / 30, publish_image)
    node.create_timer(1 / 500, publish_joints)
    if args.gripper_state_topic:
        gripper_state_pub = node.create_publisher(JointState, args.gripper_state_topic, reliable)
        node.create_timer(1 / 50, publish_gripper)
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    while time.monotonic() - t0 < args.duration and not stop[0]:
        rclpy.spin_once(node, timeout_sec=0.01)
    with open(args.out, "w") as f:
        json.dump(received, f)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
