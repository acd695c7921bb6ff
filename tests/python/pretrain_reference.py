"""PyTorch reference for mcr's pre-training objectives, written the way the authors' released
trainer (R3M's for time contrast) writes them.

Writes into OUT_DIR:
  heads.safetensors  seeded weights of the two heads under mcr's names (dynamics.0.*,
                     dynamics.2.*, action.0.*, action.1.* (LayerNorm), action.3.*, action.5.*,
                     action.7.*)
  case.safetensors   a fixed batch and PyTorch's answers: z [B,5,D], windows [B,2,62],
                     actions [B,5,7], shuffles_s0 / shuffles_s2 [3,B] (indices, as floats),
                     tcl, dyn, act (scalars), grad_z (of tcl + dyn + act), and grad.<name> for
                     every head parameter
"""
import os
import sys

import torch
from safetensors.torch import save_file

B, D, WINDOW, ACTION = 6, 32, 3 * 16 + 2 * 7, 7
EPS = 1e-8


def sim(a, b):
    return -torch.linalg.norm(a - b, dim=-1)


def derangement(n, gen):
    # Any permutation without fixed points will do for the reference: a random cyclic shift.
    shift = int(torch.randint(1, n, (1,), generator=gen))
    perm = torch.randperm(n, generator=gen)
    out = torch.empty(n, dtype=torch.long)
    out[perm] = perm[(torch.arange(n) + shift) % n]
    return out


def make_heads(dim, window):
    """The dynamics and action heads, as mcr builds them, for features of `dim`."""
    dynamics = torch.nn.Sequential(torch.nn.Linear(window, 1024), torch.nn.ReLU(), torch.nn.Linear(1024, dim))
    action = torch.nn.Sequential(
        torch.nn.Linear(dim, 50), torch.nn.LayerNorm(50), torch.nn.Tanh(),
        torch.nn.Linear(50, 512), torch.nn.ReLU(), torch.nn.Linear(512, 512), torch.nn.ReLU(),
        torch.nn.Linear(512, ACTION),
    )
    return dynamics, action


def objectives(z, windows, actions, dynamics, action, shuffles_s0, shuffles_s2):
    """MCR's three losses on features z [B, 5, D] of frames in the sampler's order (start, end,
    s0, s1, s2): time contrast as R3M's trainer writes it, dynamics alignment, action prediction."""
    es0, es1, es2 = z[:, 2], z[:, 3], z[:, 4]
    sim_0_2, sim_1_2, sim_0_1 = sim(es2, es0), sim(es2, es1), sim(es1, es0)
    neg2 = torch.stack([sim(es2, es2[shuffles_s2[k]]) for k in range(3)], -1)
    neg0 = torch.stack([sim(es0, es0[shuffles_s0[k]]) for k in range(3)], -1)
    smoothloss1 = -torch.log(EPS + (torch.exp(sim_1_2) / (EPS + torch.exp(sim_0_2) + torch.exp(sim_1_2) + torch.exp(neg2).sum(-1))))
    smoothloss2 = -torch.log(EPS + (torch.exp(sim_0_1) / (EPS + torch.exp(sim_0_1) + torch.exp(sim_0_2) + torch.exp(neg0).sum(-1))))
    tcl = ((smoothloss1 + smoothloss2) / 2.0).mean()

    p0, p2 = dynamics(windows[:, 0]), dynamics(windows[:, 1])

    def align(anchor, own, other):
        pos, neg = sim(anchor, own), sim(anchor, other)
        return -torch.log(EPS + torch.exp(pos) / (EPS + torch.exp(pos) + torch.exp(neg)))
    dyn = ((align(es0, p0, p2) + align(es2, p2, p0)) / 2.0).mean()

    act = torch.nn.functional.mse_loss(action(z), actions)
    return tcl, dyn, act


def main(out):
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(11)
    dynamics, action = make_heads(D, WINDOW)
    with torch.no_grad():
        action[1].weight.uniform_(0.5, 1.5)
        action[1].bias.normal_(0, 0.1)
    heads = {f"dynamics.{k}": v for k, v in dynamics.state_dict().items()}
    heads.update({f"action.{k}": v for k, v in action.state_dict().items()})
    save_file({k: v.clone().contiguous() for k, v in heads.items()}, os.path.join(out, "heads.safetensors"))

    gen = torch.Generator().manual_seed(5)
    # Features a few units apart, as an encoder's are: the exponentials neither vanish nor saturate.
    z = (torch.randn(B, 5, D, generator=gen) * 0.15).requires_grad_(True)
    windows = torch.randn(B, 2, WINDOW, generator=gen)
    actions = torch.randn(B, 5, ACTION, generator=gen)
    shuffles_s0 = torch.stack([derangement(B, gen) for _ in range(3)])
    shuffles_s2 = torch.stack([derangement(B, gen) for _ in range(3)])

    tcl, dyn, act = objectives(z, windows, actions, dynamics, action, shuffles_s0, shuffles_s2)
    (tcl + dyn + act).backward()

    case = {
        "z": z.detach(), "windows": windows, "actions": actions,
        "shuffles_s0": shuffles_s0.float(), "shuffles_s2": shuffles_s2.float(),
        "tcl": tcl.detach().reshape(1), "dyn": dyn.detach().reshape(1), "act": act.detach().reshape(1),
        "grad_z": z.grad,
    }
    for prefix, module in (("dynamics", dynamics), ("action", action)):
        for name, p in module.named_parameters():
            case[f"grad.{prefix}.{name}"] = p.grad
    save_file({k: v.clone().contiguous() for k, v in case.items()}, os.path.join(out, "case.safetensors"))
    print(f"tcl {tcl.item():.6f} dyn {dyn.item():.6f} act {act.item():.6f}")


if __name__ == "__main__":
    main(sys.argv[1])
