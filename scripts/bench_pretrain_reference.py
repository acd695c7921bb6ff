"""PyTorch reference for `mcr pretrain`'s step, for scripts/bench-pretrain.sh: the same recipe
(torchvision ResNet-18 without its classifier, trainable, BatchNorm in training mode; a batch of
B samples x 5 frames at 224x224; MCR's three objectives, time contrast as R3M's trainer writes
it, dynamics alignment and action prediction with mcr's head shapes; Adam, lr 3e-4) on random
inputs, timed in seconds per step after one warm-up step. Prints one JSON line per layout
(contiguous NCHW, then channels-last, PyTorch's CPU fast path for convolutions).
"""
import argparse
import json
import time

import torch
import torchvision

EPS = 1e-8
FRAMES, ACTION = 5, 7


def sim(a, b):
    return -torch.linalg.norm(a - b, dim=-1)


def losses(z, windows, actions, dynamics, action, gen):
    b = z.shape[0]
    es0, es1, es2 = z[:, 2], z[:, 3], z[:, 4]
    shuffle = lambda: torch.stack([(torch.arange(b) + int(torch.randint(1, b, (1,), generator=gen))) % b for _ in range(3)])
    s0, s2 = shuffle(), shuffle()
    sim_0_2, sim_1_2, sim_0_1 = sim(es2, es0), sim(es2, es1), sim(es1, es0)
    neg2 = torch.stack([sim(es2, es2[s2[k]]) for k in range(3)], -1)
    neg0 = torch.stack([sim(es0, es0[s0[k]]) for k in range(3)], -1)
    l1 = -torch.log(EPS + torch.exp(sim_1_2) / (EPS + torch.exp(sim_0_2) + torch.exp(sim_1_2) + torch.exp(neg2).sum(-1)))
    l2 = -torch.log(EPS + torch.exp(sim_0_1) / (EPS + torch.exp(sim_0_1) + torch.exp(sim_0_2) + torch.exp(neg0).sum(-1)))
    tcl = ((l1 + l2) / 2).mean()
    p0, p2 = dynamics(windows[:, 0]), dynamics(windows[:, 1])

    def align(anchor, own, other):
        pos, neg = sim(anchor, own), sim(anchor, other)
        return -torch.log(EPS + torch.exp(pos) / (EPS + torch.exp(pos) + torch.exp(neg)))

    dyn = ((align(es0, p0, p2) + align(es2, p2, p0)) / 2).mean()
    act = torch.nn.functional.mse_loss(action(z), actions)
    return tcl + dyn + act


def seconds_per_step(batch, steps, window, channels_last):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    net = torchvision.models.resnet18(weights=None)
    net.fc = torch.nn.Identity()
    dim = 512
    dynamics = torch.nn.Sequential(torch.nn.Linear(window, 1024), torch.nn.ReLU(), torch.nn.Linear(1024, dim))
    action = torch.nn.Sequential(
        torch.nn.Linear(dim, 50), torch.nn.LayerNorm(50), torch.nn.Tanh(),
        torch.nn.Linear(50, 512), torch.nn.ReLU(), torch.nn.Linear(512, 512), torch.nn.ReLU(),
        torch.nn.Linear(512, ACTION),
    )
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    net = net.to(memory_format=fmt).train()
    params = list(net.parameters()) + list(dynamics.parameters()) + list(action.parameters())
    adam = torch.optim.Adam(params, lr=3e-4)
    images = torch.randn(batch * FRAMES, 3, 224, 224, generator=gen).to(memory_format=fmt)
    windows = torch.randn(batch, 2, window, generator=gen)
    actions = torch.randn(batch, FRAMES, ACTION, generator=gen)
    times = []
    for _ in range(steps + 1):
        t = time.perf_counter()
        z = net(images).view(batch, FRAMES, dim)
        total = losses(z, windows, actions, dynamics, action, gen)
        adam.zero_grad()
        total.backward()
        adam.step()
        times.append(time.perf_counter() - t)
    return sum(times[1:]) / steps


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--window", type=int, default=3 * 16 + 2 * 7, help="the dynamics head's input")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    for channels_last in (False, True):
        s = seconds_per_step(a.batch, a.steps, a.window, channels_last)
        layout = "channels_last" if channels_last else "nchw"
        print(json.dumps({"layout": layout, "seconds_per_step": s, "threads": a.threads, "batch": a.batch}))


if __name__ == "__main__":
    main()
