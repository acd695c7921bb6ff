"""The external reaction benchmark (scripts/bench-reaction.sh runs it in a private network
namespace): how fast a policy node's commands follow a change of scene, timed from outside by an
rclpy peer, for `mcr run` and for the Python node a user would write instead, in one run.

Roles (the first argument):
  peer       plays the RealSense (640x480 rgb8 at --camera-hz) and the UR driver (a still
             JointState at --joint-hz) and listens to the commands. Once commands have flowed
             for --settle-s it switches the camera between two scenes --switches times, every
             --switch-s ± 25 % (seeded: the same schedule for every node, every phase of its
             cycle sampled), and writes every frame it published and every command it received
             to --out.
  reference  the Python node: rclpy + PyTorch eager, the bundle's weights with the same
             preprocessing (PIL Resize 256, CenterCrop 224, ImageNet normalisation), proprio
             (UR5e DH forward kinematics) and head, a 10 Hz-style timer on the newest frame, and
             the filter's speed clamp; --bf16 runs encoder and head under CPU bf16 autocast;
             --int8 runs the encoder as PyTorch's static int8 quantisation makes it (the same
             scripts/quantize_encoder.py as mcr quantize, calibrated on the peer's two scenes),
             frozen TorchScript.
  main       runs the peer against each node in turn (mcr fp32, mcr bf16, Python fp32, Python
             bf16, and mcr int8 and Python int8 where the bundle carries an int8 encoder), then
             prints the table and the ratios.

Reaction: from the publish of the first frame of a new scene to the arrival of the first command
nearer the new scene's command level than the old one's. A scene's level is the median command
over the second half of its segments, so each node is judged against its own output.
"""
import argparse
import json
import math
import os
import pathlib
import re
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np

# 900 KB frames need a larger socket buffer than Linux's default for Fast DDS (docs/standin.md).
FASTDDS_PROFILE = pathlib.Path(__file__).resolve().parent.parent / "launch_configs" / "fastdds-big-buffers.xml"
JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
GRIPPER_JOINT = "robotiq_85_left_knuckle_joint"
IMAGE_TOPIC, JOINTS_TOPIC, CMD_TOPIC = "/camera/camera/color/image_raw", "/joint_states", "/servo_node/delta_twist_cmds"


def use_big_buffers():
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(FASTDDS_PROFILE)
    os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = str(FASTDDS_PROFILE)


def scenes():
    """Two 640x480 scenes that differ everywhere: gradients and blocks, and their negative rolled."""
    y, x = np.mgrid[0:480, 0:640]
    a = np.stack([(x * 255) // 640, (y * 255) // 480, ((x // 32 + y // 32) % 2) * 200], axis=-1).astype(np.uint8)
    b = np.roll(255 - a, (120, 160), axis=(0, 1))
    return a, b


# ---------------------------------------------------------------------------------------- peer


def peer(args):
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Image, JointState

    use_big_buffers()
    rclpy.init()
    node = rclpy.create_node("mcr_reaction_peer")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    image_pub = node.create_publisher(Image, IMAGE_TOPIC, reliable)
    joint_pub = node.create_publisher(JointState, JOINTS_TOPIC, reliable)
    frames = [Image(height=480, width=640, encoding="rgb8", step=640 * 3, data=s.tobytes()) for s in scenes()]
    rng = np.random.default_rng(args.seed)
    t0 = time.monotonic()
    log = {"frames": [], "commands": [], "switches": []}
    state = {"first_command": None, "switch_at": None, "scene": 0, "done": False}

    def on_command(m):
        t = time.monotonic() - t0
        if state["first_command"] is None:
            state["first_command"] = t
        v = m.twist
        log["commands"].append([t, v.linear.x, v.linear.y, v.linear.z, v.angular.x, v.angular.y, v.angular.z])

    node.create_subscription(TwistStamped, CMD_TOPIC, on_command, reliable)

    def publish_image():
        t = time.monotonic() - t0
        first = state["first_command"]
        if state["switch_at"] is None and first is not None and t - first >= args.settle_s:
            state["switch_at"] = t
        if state["switch_at"] is not None and t >= state["switch_at"] and not state["done"]:
            if len(log["switches"]) == args.switches:
                # The last segment ends here; the camera keeps running until the peer stops, so
                # the node never sees a stale stream inside the timed window.
                state["done"] = True
                log["end"] = t
            else:
                state["scene"] ^= 1
                log["switches"].append(t)
                # A fixed interval would be a whole number of control periods, so every switch
                # would land at the same point of the node's cycle: one phase measured 30 times.
                # Intervals drawn from ±25 % sample every phase.
                state["switch_at"] += args.switch_s * rng.uniform(0.75, 1.25)
        m = frames[state["scene"]]
        m.header.stamp = node.get_clock().now().to_msg()
        image_pub.publish(m)
        log["frames"].append([time.monotonic() - t0, state["scene"]])

    def publish_joints():
        m = JointState()
        m.header.stamp = node.get_clock().now().to_msg()
        m.name = JOINTS + [GRIPPER_JOINT]
        m.position = list(args.joints) + [args.knuckle]
        joint_pub.publish(m)

    node.create_timer(1 / args.camera_hz, publish_image)
    node.create_timer(1 / args.joint_hz, publish_joints)
    print("started", flush=True)
    while not state["done"]:
        rclpy.spin_once(node, timeout_sec=0.01)
        if state["first_command"] is None and time.monotonic() - t0 > args.ready_timeout_s:
            sys.exit(f"peer: no command arrived in {args.ready_timeout_s} s")
    with open(args.out, "w") as f:
        json.dump(log, f)
    node.destroy_node()
    rclpy.shutdown()


# ----------------------------------------------------------------------------------- reference

UR5E_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
UR5E_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
UR5E_ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def forward_kinematics(q):
    """Base → flange from the UR5e's standard DH table."""
    t = np.eye(4)
    for a, d, alpha, theta in zip(UR5E_A, UR5E_D, UR5E_ALPHA, q):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        t = t @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])
    return t


def check_loaded(what, result):
    # mcr's files leave out BatchNorm's num_batches_tracked, which eval mode never reads.
    missing = [k for k in result.missing_keys if not k.endswith("num_batches_tracked")]
    if missing or result.unexpected_keys:
        sys.exit(f"the bundle's {what} does not fit torchvision's: missing {missing}, unexpected {result.unexpected_keys}")


def load_bundle(folder):
    import torch
    import torchvision
    from safetensors.torch import load_file

    folder = pathlib.Path(folder)
    manifest = tomllib.loads((folder / "policy.toml").read_text())
    backbone = manifest["encoder"]["backbone"]
    if backbone.startswith("vit-"):
        # timm's ViT under its own names, the class token after the final norm (mcr's feature).
        sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
        from quantize_encoder import vit_shape
        from timm.models.vision_transformer import VisionTransformer

        width, depth, heads, side = vit_shape(backbone)
        encoder = VisionTransformer(img_size=side, patch_size=16, embed_dim=width, depth=depth, num_heads=heads,
                                    num_classes=0, global_pool="token")
    else:
        encoder = getattr(torchvision.models, backbone.replace("-", "").lower())(weights=None)
        encoder.fc = torch.nn.Identity()
    weights = {k: v for k, v in load_file(str(folder / manifest["encoder"]["file"])).items() if not k.startswith("fc.")}
    check_loaded("encoder", encoder.load_state_dict(weights, strict=False))
    h = load_file(str(folder / manifest["head"]["file"]))
    dim = h["bn.weight"].shape[0]
    head = torch.nn.Sequential(torch.nn.BatchNorm1d(dim), torch.nn.Linear(dim, h["fc1.weight"].shape[0]), torch.nn.ReLU(),
                               torch.nn.Linear(h["fc2.weight"].shape[1], h["fc2.weight"].shape[0]), torch.nn.ReLU(),
                               torch.nn.Linear(h["fc3.weight"].shape[1], h["fc3.weight"].shape[0]))
    names = {"bn": "0", "fc1": "1", "fc2": "3", "fc3": "5"}
    check_loaded("head", head.load_state_dict({names[k.split(".")[0]] + "." + k.split(".", 1)[1]: v for k, v in h.items() if k != "log_std"}, strict=False))
    return manifest, encoder.eval(), head.eval()


def reference(args):
    import torch
    from PIL import Image as PILImage
    from torchvision import transforms as T
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Image, JointState

    torch.set_num_threads(args.threads)
    manifest, encoder, head = load_bundle(args.policy)
    backbone = manifest["encoder"]["backbone"]
    vit = backbone.startswith("vit-")
    # A generated ViT carries VC-1's recipe: PIL's bicubic resize.
    resize = T.Resize(256, interpolation=T.InterpolationMode.BICUBIC) if vit else T.Resize(256)
    pre = T.Compose([resize, T.CenterCrop(224), T.ToTensor(), T.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])])
    if args.int8:
        sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
        from quantize_encoder import quantize, quantize_vit

        calibration = torch.stack([pre(PILImage.fromarray(scene)) for scene in scenes()])
        if vit:
            encoder = quantize_vit(encoder.state_dict(), backbone, calibration)
        else:
            encoder = quantize(encoder.state_dict(), backbone.replace("-", "").lower(), calibration)
    n = manifest["normalization"]
    p_mean, p_std = np.array(n["proprio_mean"], np.float32), np.array(n["proprio_std"], np.float32)
    p_keep = np.ones_like(p_mean)
    p_keep[n.get("proprio_held", [])] = 0.0  # dimensions the demos held still reach the head as 0
    a_mean, a_std = np.array(n["action_mean"], np.float32), np.array(n["action_std"], np.float32)
    rate = manifest["control_rate_hz"]
    limits = tomllib.loads(pathlib.Path(args.limits).read_text())

    use_big_buffers()
    rclpy.init()
    node = rclpy.create_node("python_reference_policy")
    latest = {}
    node.create_subscription(Image, IMAGE_TOPIC, lambda m: latest.__setitem__("image", m), qos_profile_sensor_data)
    node.create_subscription(JointState, JOINTS_TOPIC, lambda m: latest.__setitem__("joints", m), qos_profile_sensor_data)
    pub = node.create_publisher(TwistStamped, CMD_TOPIC, 10)

    compute_ms, frame_age_ms = [], []

    def step():
        if "image" not in latest or "joints" not in latest:
            return
        started = time.perf_counter()
        img, js = latest["image"], latest["joints"]
        # How old the frame this step answers is, by its stamp (the peer's publish time).
        frame_age_ms.append((node.get_clock().now().nanoseconds - (img.header.stamp.sec * 10**9 + img.header.stamp.nanosec)) / 1e6)
        frame = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3)
        by_name = dict(zip(js.name, js.position))
        q = [by_name[j] for j in JOINTS]
        pose = forward_kinematics(q)
        gripper = min(max(by_name[GRIPPER_JOINT] / args.gripper_closed_rad, 0.0), 1.0)
        proprio = np.concatenate([q, pose[:3, 3], pose[:3, 0], pose[:3, 1], [gripper]]).astype(np.float32)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            x = pre(PILImage.fromarray(frame)).unsqueeze(0)
            f = encoder(x).float()
            p = torch.from_numpy((proprio - p_mean) / p_std * p_keep).unsqueeze(0)
            out = head(torch.cat([f, p], 1)).float().numpy()[0]
        action = out * a_std + a_mean
        v, w = action[:3] * rate, action[3:6] * rate
        v *= min(1.0, limits["max_linear_m_s"] / max(np.linalg.norm(v), 1e-12))
        w *= min(1.0, limits["max_angular_rad_s"] / max(np.linalg.norm(w), 1e-12))
        m = TwistStamped()
        m.header.stamp = node.get_clock().now().to_msg()
        m.header.frame_id = "base_link"
        m.twist.linear.x, m.twist.linear.y, m.twist.linear.z = (float(c) for c in v)
        m.twist.angular.x, m.twist.angular.y, m.twist.angular.z = (float(c) for c in w)
        pub.publish(m)
        compute_ms.append((time.perf_counter() - started) * 1e3)

    node.create_timer(1 / rate, step)
    print("control loop at", rate, "Hz", file=sys.stderr, flush=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, SystemExit):
        pass
    if compute_ms:
        # The same words as mcr's summary, for the driver to read from either log.
        print(f"whole run: {len(compute_ms)} steps: inference p50 {rank(compute_ms, 50):.1f} / p99 {rank(compute_ms, 99):.1f} ms; "
              f"frame age at the step (by stamp) p50 {rank(frame_age_ms, 50):.1f} / p99 {rank(frame_age_ms, 99):.1f} ms", file=sys.stderr)


# ------------------------------------------------------------------------------------ analysis


def rank(values, p):
    s = sorted(values)
    return s[min(len(s), max(1, int(math.ceil(p / 100 * len(s))))) - 1]


def analyse(log, switch_s):
    """Reaction per switch, the rate held and each scene's command level, from the peer's log."""
    cmds = np.array(log["commands"])
    switches = log["switches"]
    if len(switches) < 3:
        return {"error": f"only {len(switches)} scene switches"}
    t, c = cmds[:, 0], cmds[:, 1:]
    # A held step sends exactly zero: it belongs to neither scene.
    moving = np.any(c != 0.0, axis=1)
    bounds = switches + [log["end"]]
    # Scene 0 is on before the first switch; switch k turns scene (k + 1) % 2 on.
    settled = {0: [], 1: []}
    for k, (start, stop) in enumerate(zip(bounds, bounds[1:])):
        settled[(k + 1) % 2].append(c[moving & (t >= (start + stop) / 2) & (t < stop)])
    settled = {s: np.concatenate(v) for s, v in settled.items()}
    if any(len(v) == 0 for v in settled.values()):
        return {"error": f"{int((~moving).sum())} of {len(c)} commands were holds (zero), and a scene got no moving command in the second half of its segments"}
    level = {s: np.median(v, axis=0) for s, v in settled.items()}
    separation = float(np.linalg.norm(level[0] - level[1]))
    # How far settled commands sit from their level (90th percentile, so one late straggler does
    # not void a run), against the separation: a scene's commands must sit at one level for
    # "moved to the new level" to mean anything.
    spread = max(float(np.percentile(np.linalg.norm(v - level[s], axis=1), 90)) for s, v in settled.items())
    if spread > separation / 2:
        return {"error": f"its commands do not settle on one level per scene (spread {spread:.1e} against {separation:.1e} between the scenes): "
                         f"the node answers slower than the scene switches (every {switch_s} s ± 25 %)"}
    reactions = []
    for k, start in enumerate(switches):
        new, old = level[(k + 1) % 2], level[k % 2]
        after = np.nonzero(moving & (t >= start) & (np.linalg.norm(c - new, axis=1) < np.linalg.norm(c - old, axis=1)))[0]
        if len(after) and t[after[0]] < bounds[k + 1]:
            reactions.append((t[after[0]] - start) * 1e3)
    if len(reactions) < len(switches) / 2:
        return {"error": f"its commands reached the new scene's level within only {len(reactions)} of {len(switches)} segments"}
    timed = (t >= switches[0]) & (t < log["end"])
    within = t[timed]
    periods = np.diff(within) * 1e3
    return {
        "switches": len(switches),
        "reacted": len(reactions),
        "held": int((timed & ~moving).sum()),
        "rate_hz": (len(within) - 1) / (within[-1] - within[0]),
        "period_p99_ms": rank(periods, 99),
        "reaction_p50_ms": rank(reactions, 50),
        "reaction_p90_ms": rank(reactions, 90),
        "reaction_max_ms": max(reactions),
        "levels": [level[0].tolist(), level[1].tolist()],
        "separation": separation,
        "spread": spread,
    }


# ---------------------------------------------------------------------------------------- main


def mcr_config(repo, workdir, precision, rate_hz, threads, split=False):
    """robot.toml for a benchmark node; split: with [encoder] remote, for mcr serve + mcr run."""
    text = (repo / "launch_configs/robot.toml").read_text()
    for old, new in [("../calib/", f"{repo}/calib/"), ('precision = "auto"', f'precision = "{precision}"'), ('device = "auto"', 'device = "cpu"'),
                     ("rate_hz = 10.0", f"rate_hz = {rate_hz}"), ("threads = 2", f"threads = {threads}")]:
        assert old in text, f"launch_configs/robot.toml no longer holds {old!r}"
        text = text.replace(old, new)
    if split:
        text += '\n[encoder]\nremote = { topic = "/mcr/features" }\n'
    path = workdir / f"robot-{precision}{'-split' if split else ''}.toml"
    path.write_text(text)
    return path


def main(args):
    repo = pathlib.Path(__file__).resolve().parent.parent
    workdir = pathlib.Path(args.workdir)
    home = tomllib.loads((repo / "calib/home.toml").read_text())["joint_positions_rad"]
    closed = tomllib.loads((repo / "launch_configs/robot.toml").read_text())["gripper"]["closed_position_rad"]
    limits = repo / "calib/ur5e_limits.toml"
    # Each node: the processes it is made of.
    nodes = {
        "mcr run fp32": [[args.mcr, "run", "--config", mcr_config(repo, workdir, "fp32", args.rate_hz, args.threads), "--policy", args.policy]],
        "mcr run bf16": [[args.mcr, "run", "--config", mcr_config(repo, workdir, "bf16", args.rate_hz, args.threads), "--policy", args.policy]],
        "python fp32": [[sys.executable, __file__, "reference", "--policy", args.policy, "--limits", limits,
                         "--threads", str(args.threads), "--gripper-closed-rad", str(closed)]],
    }
    nodes["python bf16 autocast"] = [nodes["python fp32"][0] + ["--bf16"]]
    if "int8" in tomllib.loads((pathlib.Path(args.policy) / "policy.toml").read_text())["encoder"]:
        nodes["mcr run int8"] = [[args.mcr, "run", "--config", mcr_config(repo, workdir, "int8", args.rate_hz, args.threads), "--policy", args.policy]]
        nodes["python int8"] = [nodes["python fp32"][0] + ["--int8"]]
    if args.split:
        # The split deployment on one machine: the encoder host's node and the robot PC's, over
        # DDS on loopback; against "mcr run fp32" it shows what the extra hop costs.
        split = mcr_config(repo, workdir, "fp32", args.rate_hz, args.threads, split=True)
        nodes["mcr split fp32"] = [[args.mcr, "serve", "--config", split, "--policy", args.policy], [args.mcr, "run", "--config", split, "--policy", args.policy]]
    chosen = [k for k in nodes if any(k.startswith(n) or k.replace(" ", "-").startswith(n) for n in args.nodes)] if args.nodes else list(nodes)
    results = {}
    for name in chosen:
        print(f"[bench-reaction] {name}: {args.switches} scene switches every {args.switch_s} s ± 25 %", file=sys.stderr, flush=True)
        log_path = workdir / (name.replace(" ", "-") + ".log")
        with open(log_path, "w") as log_file:
            env = dict(os.environ, RUST_LOG="mcr=info", PYTHONUNBUFFERED="1")
            procs = [subprocess.Popen([str(a) for a in argv], stderr=log_file, stdout=log_file, env=env) for argv in nodes[name]]
            out = workdir / (name.replace(" ", "-") + ".json")
            try:
                subprocess.run([sys.executable, __file__, "peer", "--out", out, "--switches", str(args.switches), "--switch-s", str(args.switch_s), "--seed", str(args.seed),
                                "--joint-hz", str(args.joint_hz), "--camera-hz", str(args.camera_hz), "--joints", *map(str, home)],
                               check=True, stdout=subprocess.DEVNULL, env=env)
            finally:
                for node in reversed(procs):
                    node.send_signal(signal.SIGTERM)
                    try:
                        node.wait(timeout=20)
                    except subprocess.TimeoutExpired:
                        node.kill()
        results[name] = analyse(json.loads(out.read_text()), args.switch_s)
        lines = [re.sub(r"\x1b\[[0-9;]*m", "", line) for line in log_path.read_text().splitlines() if line.strip()]
        # Both kinds of node end with a "whole run" summary (mcr's names its holds and their causes).
        summary = [line[line.index("whole run"):] for line in lines if "whole run" in line]
        results[name]["summary"] = summary[-1] if summary else "(no summary in its log)"
        figures = re.findall(r"inference p50 ([0-9.]+) / p99 ([0-9.]+) ms", results[name]["summary"])
        results[name]["inference_p50_ms"], results[name]["inference_p99_ms"] = map(float, figures[0]) if figures else (math.nan, math.nan)
        if "error" in results[name] and not summary:
            results[name]["log_tail"] = lines[-3:]
    report(results, args)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(results, indent=2))


def report(results, args):
    print(f"reaction to a scene change (frame publish → first command at the new level), {args.switches} switches {args.switch_s:g} s ± 25 % apart, "
          f"{args.camera_hz:g} Hz camera, {args.joint_hz:g} Hz joints, {args.rate_hz:g} Hz policy, {args.threads} libtorch threads")
    print(f"{'node':<22} {'rate held':>9} {'period p99':>10} {'reaction p50':>12} {'p90':>8} {'max':>8} {'reacted':>8} {'held':>5} {'compute p50/p99':>16}  levels apart / spread")
    for name, r in results.items():
        if "error" in r:
            print(f"{name:<22} no figures: {r['error']}")
            for line in r.get("log_tail", []):
                print(f"{'':<22}   {line[:400]}")
            continue
        print(f"{name:<22} {r['rate_hz']:>7.2f}Hz {r['period_p99_ms']:>8.0f}ms {r['reaction_p50_ms']:>10.0f}ms {r['reaction_p90_ms']:>6.0f}ms "
              f"{r['reaction_max_ms']:>6.0f}ms {r['reacted']:>4}/{r['switches']:<3} {r['held']:>5} {r['inference_p50_ms']:>7.0f}/{r['inference_p99_ms']:<4.0f}ms  "
              f"{r['separation']:.1e} / {r['spread']:.1e}")
    print("each node's own summary:")
    for name, r in results.items():
        print(f"  {name:<22} {r['summary'][:600]}")
    ok = {name: r for name, r in results.items() if "error" not in r}
    ref = ok.get("python fp32")
    if ref:
        print("ratios against python fp32 (> 1: faster than the Python node)")
        for name, r in ok.items():
            if name != "python fp32":
                print(f"  {name:<22} p50 {ref['reaction_p50_ms'] / r['reaction_p50_ms']:.2f}x   p90 {ref['reaction_p90_ms'] / r['reaction_p90_ms']:.2f}x")
    mcr8, py8 = ok.get("mcr run int8"), ok.get("python int8")
    if mcr8 and py8:
        print(f"  mcr run int8 against python int8: p50 {py8['reaction_p50_ms'] / mcr8['reaction_p50_ms']:.2f}x   p90 {py8['reaction_p90_ms'] / mcr8['reaction_p90_ms']:.2f}x")
    one, two = ok.get("mcr run fp32"), ok.get("mcr split fp32")
    if one and two:
        print(f"  mcr split fp32 against mcr run fp32 (the hop to the encoder host and back): reaction p50 "
              f"{two['reaction_p50_ms'] - one['reaction_p50_ms']:+.1f} ms, p90 {two['reaction_p90_ms'] - one['reaction_p90_ms']:+.1f} ms")
    a, b = ok.get("mcr run fp32"), ref
    if a and b:
        gap = max(float(np.linalg.norm(np.array(a["levels"][s]) - np.array(b["levels"][s]))) for s in (0, 1))
        print(f"mcr fp32 and python fp32 command levels differ by {gap:.1e} m/s at most ({gap / b['separation']:.1e} of the scenes' separation)")


def cli():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="role", required=True)
    p = sub.add_parser("peer", help="the camera and driver peer that times the commands")
    p.add_argument("--out", required=True)
    p.add_argument("--joints", type=float, nargs=6, required=True)
    p.add_argument("--knuckle", type=float, default=0.0)
    p.add_argument("--switches", type=int, default=30)
    p.add_argument("--switch-s", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--settle-s", type=float, default=3.0)
    p.add_argument("--camera-hz", type=float, default=30.0)
    p.add_argument("--joint-hz", type=float, default=500.0)
    p.add_argument("--ready-timeout-s", type=float, default=120.0)
    r = sub.add_parser("reference", help="the Python policy node (rclpy + PyTorch eager)")
    r.add_argument("--policy", required=True)
    r.add_argument("--limits", required=True)
    r.add_argument("--threads", type=int, default=2)
    r.add_argument("--gripper-closed-rad", type=float, default=0.7929)
    r.add_argument("--bf16", action="store_true")
    r.add_argument("--int8", action="store_true")
    m = sub.add_parser("main", help="run the peer against each node and print the figures (what bench-reaction.sh calls)")
    m.add_argument("--mcr", required=True, help="the mcr binary")
    m.add_argument("--policy", required=True, help="the bundle both kinds of node load (mcr bench bundle)")
    m.add_argument("--workdir", required=True, help="folder for configs, logs and the peer's records")
    m.add_argument("--rate-hz", type=float, default=10.0, help="the bundle's and the loops' control rate")
    m.add_argument("--threads", type=int, default=2, help="libtorch threads of every node")
    m.add_argument("--switches", type=int, default=30, help="scene switches timed per node")
    m.add_argument("--switch-s", type=float, default=1.0, help="mean seconds between switches (each drawn within ±25 %%, seeded)")
    m.add_argument("--seed", type=int, default=0, help="of the switch schedule")
    m.add_argument("--camera-hz", type=float, default=30.0)
    m.add_argument("--joint-hz", type=float, default=500.0, help="the UR driver publishes at 500 Hz")
    m.add_argument("--nodes", nargs="*", help="run only these (prefixes: mcr, python, 'mcr run fp32', ...)")
    m.add_argument("--split", action="store_true", help="also the split deployment: mcr serve + mcr run over DDS on loopback")
    m.add_argument("--json", help="also write every figure here")
    args = ap.parse_args()
    {"peer": peer, "reference": reference, "main": main}[args.role](args)


if __name__ == "__main__":
    cli()
