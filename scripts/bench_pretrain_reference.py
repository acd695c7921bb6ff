"""PyTorch reference for `mcr pretrain`'s step, for scripts/bench-pretrain.sh: the same recipe
(torchvision ResNet-18 without its classifier, trainable, BatchNorm in training mode; a batch of
B samples x 5 frames at 224x224; MCR's three objectives, time contrast as R3M's trainer writes
it, dynamics alignment and action prediction with mcr's head shapes; Adam, lr 3e-4) on random
inputs, timed in seconds per step after warm-up steps. Prints one JSON line per form: fp32 in
the contiguous NCHW layout, fp32 channels-last (PyTorch's CPU fast path for convolutions), and
channels-last under CPU autocast to bfloat16 (what `mcr pretrain` runs on CPUs with native bf16;
weights, BatchNorm and Adam stay fp32 in both).
"""
import argparse
import json
import sys
import time
from pathlib import Path

import torch
import torchvision

# The objectives and heads as the test suite's reference writes them (tests/python), so the
# benchmark times the very losses mcr's are checked against.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "python"))
from pretrain_reference import ACTION, derangement, make_heads, objectives  # noqa: E402

FRAMES = 5


def seconds_per_step(batch, steps, window, channels_last, bf16, warmup=1):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    net = torchvision.models.resnet18(weights=None)
    net.fc = torch.nn.Identity()
    dim = 512
    dynamics, action = make_heads(dim, window)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    net = net.to(memory_format=fmt).train()
    params = list(net.parameters()) + list(dynamics.parameters()) + list(action.parameters())
    adam = torch.optim.Adam(params, lr=3e-4)
    images = torch.randn(batch * FRAMES, 3, 224, 224, generator=gen).to(memory_format=fmt)
    windows = torch.randn(batch, 2, window, generator=gen)
    actions = torch.randn(batch, FRAMES, ACTION, generator=gen)
    times = []
    for _ in range(steps + warmup):
        t = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            z = net(images).float().view(batch, FRAMES, dim)
        shuffles = [torch.stack([derangement(batch, gen) for _ in range(3)]) for _ in range(2)]
        total = sum(objectives(z, windows, actions, dynamics, action, *shuffles))
        adam.zero_grad()
        total.backward()
        adam.step()
        times.append(time.perf_counter() - t)
    return sum(times[warmup:]) / steps


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    p.add_argument("--forms", default="nchw,channels_last", help="of nchw, channels_last, channels_last_bf16")
    p.add_argument("--window", type=int, default=3 * 16 + 2 * 7, help="the dynamics head's input")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    known = {"nchw": (False, False), "channels_last": (True, False), "channels_last_bf16": (True, True)}
    for layout in a.forms.split(","):
        channels_last, bf16 = known[layout]
        s = seconds_per_step(a.batch, a.steps, a.window, channels_last, bf16, a.warmup)
        print(json.dumps({"layout": layout, "seconds_per_step": s, "threads": a.threads, "batch": a.batch}))


if __name__ == "__main__":
    main()
