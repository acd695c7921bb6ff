"""Loads an `mcr export --format lerobot` dataset with the `lerobot` package itself and prints
JSON for the Rust test to compare with mcr's own reader.

  python lerobot_load.py DATASET FRAMES_DIR [INDEX ...]

Prints: the format version, fps, episode and frame counts, the features, every row's indices,
timestamp, task, state, action and flags (via `LeRobotDataset.__getitem__`, as training reads
them), the sha256 of every stored image's bytes (read with pyarrow), how far `meta/stats.json`
is from statistics NumPy computes over the loaded rows, and a batch through a torch DataLoader
with `delta_timestamps` (ACT's action chunks). The decoded frames at each INDEX are written to
FRAMES_DIR/<index>.rgb as height x width x 3 bytes (LeRobot's float image x 255, rounded).
"""
import glob
import hashlib
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
import torch
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset


QUANTILES = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)]


def linear_quantile(sorted_values, q):
    """NumPy's default rule on an already sorted column (images are too large to copy as floats)."""
    pos = q * (len(sorted_values) - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(sorted_values) - 1)
    a, b = float(sorted_values[lo]), float(sorted_values[hi])
    return a + (b - a) * (pos - lo)


def stats_gap(ours, columns, scale=1.0):
    """Largest |ours - numpy| per statistic, over `columns` (one 1-d array per dimension or
    channel; `scale` turns image bytes into LeRobot's [0, 1])."""
    numpy = {key: [] for key in ["min", "max", "mean", "std"] + [k for k, _ in QUANTILES]}
    for column in columns:
        values = np.sort(column)
        numpy["min"].append(float(values[0]) * scale)
        numpy["max"].append(float(values[-1]) * scale)
        numpy["mean"].append(values.mean(dtype=np.float64) * scale)
        numpy["std"].append(values.std(dtype=np.float64) * scale)
        for key, q in QUANTILES:
            numpy[key].append(linear_quantile(values, q) * scale)
    gap = {key: float(np.max(np.abs(np.asarray(ours[key], dtype=np.float64).reshape(-1) - np.asarray(v)))) for key, v in numpy.items()}
    gap["count"] = int(np.asarray(ours["count"]).reshape(-1)[0])
    return gap


def main():
    root, frames_dir, indices = sys.argv[1], sys.argv[2], [int(i) for i in sys.argv[3:]]
    ds = LeRobotDataset("mcr/export", root=root)
    camera = ds.meta.camera_keys[0]
    rows, states, actions, images = [], [], [], []
    for i in range(len(ds)):
        item = ds[i]
        state, action = item["observation.state"].numpy(), item["action"].numpy()
        states.append(state)
        actions.append(action)
        pixels = (item[camera] * 255.0).round().to(torch.uint8)
        images.append(pixels.reshape(3, -1).numpy())
        rows.append({
            "index": int(item["index"]),
            "episode_index": int(item["episode_index"]),
            "frame_index": int(item["frame_index"]),
            "timestamp": float(item["timestamp"]),
            "task": item["task"],
            "state": state.tolist(),
            "action": action.tolist(),
            "done": bool(item["next.done"]),
            "success": bool(item["next.success"]) if "next.success" in item else None,
        })
        if i in indices:
            with open(os.path.join(frames_dir, f"{i}.rgb"), "wb") as f:
                f.write(pixels.permute(1, 2, 0).contiguous().numpy().tobytes())
    sha = []
    for path in sorted(glob.glob(os.path.join(root, "data/*/*.parquet"))):
        for cell in pq.read_table(path, columns=[camera]).column(camera).to_pylist():
            sha.append(hashlib.sha256(cell["bytes"]).hexdigest())
    stats = ds.meta.stats
    gaps = {
        "observation.state": stats_gap(stats["observation.state"], np.stack(states).T),
        "action": stats_gap(stats["action"], np.stack(actions).T),
        camera: stats_gap(stats[camera], np.concatenate(images, axis=1), scale=1 / 255),
    }
    chunked = LeRobotDataset("mcr/export", root=root, delta_timestamps={"action": [k / ds.fps for k in range(5)], camera: [-1 / ds.fps, 0.0]})
    batch = next(iter(torch.utils.data.DataLoader(chunked, batch_size=4, shuffle=False, num_workers=0)))
    print(json.dumps({
        "codebase_version": CODEBASE_VERSION,
        "info_version": ds.meta.info["codebase_version"],
        "fps": ds.fps,
        "num_episodes": ds.num_episodes,
        "num_frames": ds.num_frames,
        "camera": camera,
        "image_shape": list(ds.meta.features[camera]["shape"]),
        "state_names": ds.meta.features["observation.state"]["names"],
        "action_names": ds.meta.features["action"]["names"],
        "episodes": [{"length": int(e["length"]), "from": int(e["dataset_from_index"]), "source": e["mcr/source_file"], "seed": e["mcr/seed"]} for e in ds.meta.episodes],
        "rows": rows,
        "image_sha256": sha,
        "stats_gap": gaps,
        "chunk_batch": {
            "action": list(batch["action"].shape),
            "image": list(batch[camera].shape),
            "action_is_pad": batch["action_is_pad"].tolist(),
            "first_actions": batch["action"][0].tolist(),
        },
    }))


if __name__ == "__main__":
    main()
