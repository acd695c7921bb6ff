"""PyTorch reference for `mcr bench train`: the same head (BatchNorm1d over features ‖ proprio,
Linear 1024, ReLU, Linear 1024, ReLU, Linear 7, learned log-std), the same Gaussian NLL and Adam
step at the same batch, on random inputs. Prints JSON {"steps_per_s": ...}."""
import argparse
import json
import math
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--feature-dim", type=int, default=2048)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    d = args.feature_dim + 16
    net = torch.nn.Sequential(torch.nn.BatchNorm1d(d), torch.nn.Linear(d, 1024), torch.nn.ReLU(),
                              torch.nn.Linear(1024, 1024), torch.nn.ReLU(), torch.nn.Linear(1024, 7))
    log_std = torch.nn.Parameter(torch.zeros(7))
    opt = torch.optim.Adam(list(net.parameters()) + [log_std], lr=1e-4)
    n = args.batch * 8
    x, y = torch.randn(n, d), torch.randn(n, 7)

    def step(k):
        idx = torch.arange(k * args.batch, (k + 1) * args.batch) % n
        mean = net(x[idx])
        z = (y[idx] - mean) / log_std.exp()
        loss = (0.5 * z.pow(2).sum(-1) + log_std.sum() + 0.5 * math.log(2 * math.pi) * 7).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    net.train()
    for k in range(10):
        step(k)
    t = time.perf_counter()
    for k in range(args.steps):
        step(k)
    print(json.dumps({"steps_per_s": args.steps / (time.perf_counter() - t)}))


if __name__ == "__main__":
    main()
