"""LeRobot datasets for mcr's reader, written by others' code, and what PyAV decodes of them.

  python lerobot_fixture.py droid OUT EPISODES FRAMES [--v21]
      A DROID-shaped dataset written by lerobot's own writer (LeRobotDataset.create, add_frame,
      save_episode; v3.0, AV1 through SVT-AV1 as lerobot encodes by default): DROID's fps (15),
      robot type, two of its cameras at 180 x 320, its state and action features and names.
      The gripper's (1,)-shaped features are left out: lerobot 0.4.4 cannot write a (1,) float
      with this venv's NumPy ("only 0-dimensional arrays can be converted to Python scalars").
      With --v21 the same episodes are then laid out as v2.1 (a parquet file and a video per
      episode, meta/episodes.jsonl and episodes_stats.jsonl) from lerobot's v3.0 files: rows
      copied, each episode's frames cut out of the shared video by PyAV and re-encoded, the
      first camera in H.264 (libx264) and the second in HEVC (libx265), the other codecs
      LeRobot writes, so the three are read between the two layouts.
      Prints JSON: the episodes' lengths, their first rows' values and the dataset's stats.

  python lerobot_fixture.py decode ROOT CAMERA EPISODE OUT_DIR
      Every frame of EPISODE as PyAV decodes it, chosen by timestamp as lerobot's decoder
      chooses (seek to the key frame before the first, decode to the last, nearest within
      1e-4 s), written as OUT_DIR/<frame>.rgb (height x width x 3 bytes); prints the decode
      rate in frames a second.

  python lerobot_fixture.py bench ROOT CAMERA EPISODES SAMPLES
      PyAV with lerobot's selection on the same work as `mcr bench lerobot`: the first EPISODES
      episodes decoded whole, then SAMPLES pre-training samples (five sorted frames of a random
      episode); prints JSON with frames a second for each.

  python lerobot_fixture.py many ROOT N
      The v3.0 dataset at ROOT's episode index grown to N episodes (its rows repeated with new
      indices, every column lerobot writes kept), for timing how long opening a big dataset takes.
"""
import glob
import json
import os
import shutil
import sys
import time

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

TOLERANCE_S = 1e-4
JOINTS = [f"joint_{i}" for i in range(7)]
CARTESIAN = ["x", "y", "z", "roll", "pitch", "yaw"]
CAMERAS = ["observation.images.exterior_1_left", "observation.images.wrist_left"]


def features():
    video = {"dtype": "video", "shape": (180, 320, 3), "names": ["height", "width", "channels"]}
    vec = lambda names: {"dtype": "float32", "shape": (len(names),), "names": {"axes": names}}
    return {
        "observation.state.cartesian_position": vec(CARTESIAN),
        "observation.state.joint_position": vec(JOINTS),
        "observation.state": vec(JOINTS + ["gripper"]),
        CAMERAS[0]: video,
        CAMERAS[1]: video,
        "action.cartesian_velocity": vec(CARTESIAN),
        "action.joint_position": vec(JOINTS),
        "action": vec(JOINTS + ["gripper"]),
    }


def frame_image(camera, episode, t):
    """A scene with texture and a moving block, different per camera and episode."""
    h, w = 180, 320
    y, x = np.mgrid[0:h, 0:w]
    img = np.empty((h, w, 3), np.uint8)
    img[..., 0] = (x * 0.7 + episode * 23) % 256
    img[..., 1] = (y * 1.2 + camera * 80) % 256
    img[..., 2] = ((x // 16 + y // 16) % 2) * 90 + 40
    cx = 20 + (t * 9 + episode * 13) % (w - 60)
    img[60:110, cx:cx + 40] = [230, 200 - camera * 120, 40]
    return img


def droid(out, episodes, frames, v21):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id="local/droid_shaped", root=out, robot_type="Franka", fps=15,
                               features=features(), use_videos=True)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        n = frames + (e % 3)
        joints = np.cumsum(rng.normal(0, 0.05, (n, 7)), 0).astype(np.float32)
        cart = np.cumsum(rng.normal(0, 0.01, (n, 6)), 0).astype(np.float32)
        grip = (np.arange(n) / n).astype(np.float32)[:, None]
        for t in range(n):
            ds.add_frame({
                "observation.state.cartesian_position": cart[t],
                "observation.state.joint_position": joints[t],
                "observation.state": np.concatenate([joints[t], grip[t]]),
                CAMERAS[0]: frame_image(0, e, t),
                CAMERAS[1]: frame_image(1, e, t),
                "action.cartesian_velocity": (cart[min(t + 1, n - 1)] - cart[t]) * 15,
                "action.joint_position": joints[min(t + 1, n - 1)],
                "action": np.concatenate([joints[min(t + 1, n - 1)], grip[t]]),
                "task": ["pick up the cup", "wipe the table"][e % 2],
            })
        ds.save_episode()
    ds.finalize()
    if v21:
        to_v21(out)
    meta = json.load(open(os.path.join(out, "meta", "info.json")))
    data = pq.read_table(sorted(glob.glob(os.path.join(out, "data", "**", "*.parquet"), recursive=True))[0]).to_pydict()
    first = {k: [float(v) for v in data[k][0]] for k in ["observation.state", "action", "observation.state.cartesian_position"]}
    stats = json.load(open(os.path.join(out, "meta", "stats.json"))) if os.path.exists(os.path.join(out, "meta", "stats.json")) else None
    print(json.dumps({"version": meta["codebase_version"], "fps": meta["fps"], "total_episodes": meta["total_episodes"],
                      "first_rows": first,
                      "stats": {k: {"mean": stats[k]["mean"], "std": stats[k]["std"]} for k in ["observation.state", "action"]} if stats else None}))


def to_v21(root):
    """lerobot v2.1's layout for the v3.0 dataset at root, in place."""
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    eps = pq.read_table(sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))[0]).to_pylist()
    data = pq.read_table(sorted(glob.glob(os.path.join(root, "data", "*", "*.parquet")))[0])
    cameras = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    codecs = dict(zip(CAMERAS, [("libx264", "h264"), ("libx265", "hevc")]))
    os.makedirs(os.path.join(root, "v21", "data", "chunk-000"))
    episode_col = data.column("episode_index").to_numpy()
    lines, stats_lines = [], []
    for ep in eps:
        i = ep["episode_index"]
        rows = data.filter(pa.array(episode_col == i))
        # v2.1 writes lists (datasets' Sequence), not fixed-size lists.
        cols = {}
        for name in rows.column_names:
            c = rows.column(name)
            if pa.types.is_fixed_size_list(c.type):
                c = c.cast(pa.list_(c.type.value_type))
            cols[name] = c
        pq.write_table(pa.table(cols), os.path.join(root, "v21", "data", "chunk-000", f"episode_{i:06d}.parquet"))
        for cam in cameras:
            src = os.path.join(root, "videos", cam, f"chunk-{ep[f'videos/{cam}/chunk_index']:03d}",
                               f"file-{ep[f'videos/{cam}/file_index']:03d}.mp4")
            dst_dir = os.path.join(root, "v21", "videos", "chunk-000", cam)
            os.makedirs(dst_dir, exist_ok=True)
            cut(src, ep[f"videos/{cam}/from_timestamp"], ep["length"], info["fps"], os.path.join(dst_dir, f"episode_{i:06d}.mp4"),
                codecs[cam][0])
        lines.append(json.dumps({"episode_index": i, "tasks": ep["tasks"], "length": ep["length"]}))
        st = {}
        for name in ["observation.state", "action", "observation.state.cartesian_position", "action.cartesian_velocity"]:
            v = np.array(rows.column(name).to_pylist(), np.float64)
            st[name] = {"mean": v.mean(0).tolist(), "std": v.std(0).tolist(), "min": v.min(0).tolist(),
                        "max": v.max(0).tolist(), "count": [len(v)]}
        stats_lines.append(json.dumps({"episode_index": i, "stats": st}))
    for old in ["data", "videos"]:
        shutil.rmtree(os.path.join(root, old))
        shutil.move(os.path.join(root, "v21", old), os.path.join(root, old))
    shutil.rmtree(os.path.join(root, "v21"))
    shutil.rmtree(os.path.join(root, "meta", "episodes"))
    os.remove(os.path.join(root, "meta", "stats.json"))
    open(os.path.join(root, "meta", "episodes.jsonl"), "w").write("\n".join(lines) + "\n")
    open(os.path.join(root, "meta", "episodes_stats.jsonl"), "w").write("\n".join(stats_lines) + "\n")
    info.update({"codebase_version": "v2.1", "total_chunks": 1, "total_videos": len(eps) * len(cameras),
                 "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"})
    for k in ["data_files_size_in_mb", "video_files_size_in_mb"]:
        info.pop(k, None)
    for cam in cameras:
        info["features"][cam]["info"] = {"video.codec": codecs[cam][1], "video.pix_fmt": "yuv420p", "video.fps": info["fps"]}
    json.dump(info, open(os.path.join(root, "meta", "info.json"), "w"), indent=4)


def cut(src, start, length, fps, dst, codec):
    """Frames [start, start + length / fps) of src as their own video in `codec` (lerobot's
    settings: a key frame every 2 frames, yuv420p)."""
    inp = av.open(src)
    frames = [f.to_ndarray(format="rgb24") for f in inp.decode(video=0)
              if start - TOLERANCE_S <= float(f.pts * f.time_base) < start + length / fps - TOLERANCE_S]
    inp.close()
    assert len(frames) == length, (src, start, len(frames), length)
    out = av.open(dst, "w")
    options = {"g": "2", "crf": "30"}
    if codec == "libx265":
        options["x265-params"] = "keyint=2:log-level=error"
    s = out.add_stream(codec, rate=fps, options=options)
    s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
    for img in frames:
        for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            out.mux(p)
    for p in s.encode():
        out.mux(p)
    out.close()


def lerobot_select(path, timestamps):
    """lerobot's decode_video_frames (pyav): seek back to a key frame, decode to the last
    timestamp, the nearest frame of each within the tolerance."""
    c = av.open(path)
    s = c.streams.video[0]
    c.seek(int(min(timestamps) / s.time_base), stream=s, backward=True, any_frame=False)
    loaded, loaded_ts = [], []
    for f in c.decode(s):
        ts = float(f.pts * f.time_base)
        loaded.append(f.to_ndarray(format="rgb24"))
        loaded_ts.append(ts)
        if ts >= max(timestamps):
            break
    c.close()
    out = []
    for q in timestamps:
        d = np.abs(np.array(loaded_ts) - q)
        assert d.min() < TOLERANCE_S, (q, loaded_ts)
        out.append(loaded[int(d.argmin())])
    return out


def decode(root, camera, episode, out_dir):
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    os.makedirs(out_dir, exist_ok=True)
    if info["codebase_version"] == "v3.0":
        eps = pq.read_table(sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))[0]).to_pylist()
        ep = next(e for e in eps if e["episode_index"] == episode)
        path = os.path.join(root, info["video_path"].format(video_key=camera, chunk_index=ep[f"videos/{camera}/chunk_index"],
                                                             file_index=ep[f"videos/{camera}/file_index"]))
        from_ts = ep[f"videos/{camera}/from_timestamp"]
        data = pq.read_table(os.path.join(root, info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])))
    else:
        path = os.path.join(root, info["video_path"].format(episode_chunk=0, video_key=camera, episode_index=episode))
        from_ts = 0.0
        data = pq.read_table(os.path.join(root, info["data_path"].format(episode_chunk=0, episode_index=episode)))
    rows = [r for r in data.select(["episode_index", "frame_index", "timestamp"]).to_pylist() if r["episode_index"] == episode]
    started = time.perf_counter()
    frames = lerobot_select(path, [from_ts + r["timestamp"] for r in rows])
    seconds = time.perf_counter() - started
    for r, img in zip(rows, frames):
        open(os.path.join(out_dir, f"{r['frame_index']}.rgb"), "wb").write(np.ascontiguousarray(img).tobytes())
    print(json.dumps({"frames": len(frames), "frames_per_second": len(frames) / seconds}))


def episode_video(root, info, ep, camera):
    """An episode's video file and where the episode starts in it."""
    if info["codebase_version"] == "v3.0":
        path = os.path.join(root, info["video_path"].format(video_key=camera, chunk_index=ep[f"videos/{camera}/chunk_index"],
                                                             file_index=ep[f"videos/{camera}/file_index"]))
        return path, ep[f"videos/{camera}/from_timestamp"]
    return os.path.join(root, info["video_path"].format(episode_chunk=0, video_key=camera, episode_index=ep["episode_index"])), 0.0


def bench(root, camera, episodes, samples):
    info = json.load(open(os.path.join(root, "meta", "info.json")))
    eps = pq.read_table(sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))[0]).to_pylist()
    fps = info["fps"]
    started, frames = time.perf_counter(), 0
    for ep in eps[:episodes]:
        path, start = episode_video(root, info, ep, camera)
        frames += len(lerobot_select(path, [start + t / fps for t in range(ep["length"])]))
    whole = frames / (time.perf_counter() - started)
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for _ in range(samples):
        ep = eps[int(rng.integers(len(eps)))]
        picks = np.sort(rng.choice(ep["length"], 5, replace=True))
        path, start = episode_video(root, info, ep, camera)
        lerobot_select(path, [start + t / fps for t in picks])
    sample = samples * 5 / (time.perf_counter() - started)
    print(json.dumps({"whole_episode_frames_per_s": whole, "sample_frames_per_s": sample}))


def many(root, n):
    path = sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))[0]
    table = pq.read_table(path)
    rows = table.to_pylist()
    out = []
    offset = 0
    for i in range(n):
        r = dict(rows[i % len(rows)])
        r["episode_index"] = i
        r["dataset_from_index"], r["dataset_to_index"] = offset, offset + r["length"]
        offset += r["length"]
        out.append(r)
    pq.write_table(pa.Table.from_pylist(out, schema=table.schema), path)
    info_path = os.path.join(root, "meta", "info.json")
    info = json.load(open(info_path))
    info["total_episodes"], info["total_frames"] = n, offset
    json.dump(info, open(info_path, "w"), indent=4)
    print(json.dumps({"episodes": n, "index_bytes": os.path.getsize(path)}))


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "droid":
        droid(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), "--v21" in sys.argv)
    elif mode == "decode":
        decode(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    elif mode == "bench":
        bench(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
    elif mode == "many":
        many(sys.argv[2], int(sys.argv[3]))
    else:
        sys.exit(__doc__)
