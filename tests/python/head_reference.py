"""PyTorch reference for mcr's BatchNorm-MLP Gaussian head.

Writes into OUT_DIR:
  head.safetensors   seeded head weights under mcr's names (bn.*, fc1.*, fc2.*, fc3.*, log_std)
  case.safetensors   fixed inputs and PyTorch's answers: input, actions, loss (train-mode NLL),
                     grad.<name> for every parameter, bn.running_mean/var after that forward,
                     eval_mean (eval-mode output after it)
"""
import os
import sys

import torch
from safetensors.torch import save_file

FEATURE, PROPRIO, HIDDEN, ACTION, BATCH = 2048, 16, 1024, 7, 32


class Head(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.bn = torch.nn.BatchNorm1d(FEATURE + PROPRIO)
        self.fc1 = torch.nn.Linear(FEATURE + PROPRIO, HIDDEN)
        self.fc2 = torch.nn.Linear(HIDDEN, HIDDEN)
        self.fc3 = torch.nn.Linear(HIDDEN, ACTION)
        self.log_std = torch.nn.Parameter(torch.zeros(ACTION))

    def forward(self, x):
        return self.fc3(torch.relu(self.fc2(torch.relu(self.fc1(self.bn(x))))))


def main(out):
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(3)
    head = Head()
    with torch.no_grad():
        head.log_std.uniform_(-1.0, 0.5)
        head.bn.weight.uniform_(0.5, 1.5)
        head.bn.bias.normal_(0, 0.1)
        head.bn.running_mean.normal_(0, 0.5)
        head.bn.running_var.uniform_(0.5, 2.0)
    weights = {k: v.clone().contiguous() for k, v in head.state_dict().items() if not k.endswith("num_batches_tracked")}
    save_file(weights, os.path.join(out, "head.safetensors"))

    x = torch.randn(BATCH, FEATURE + PROPRIO) * 2.0 + 0.3
    actions = torch.randn(BATCH, ACTION)
    head.train()
    mean = head(x)
    dist = torch.distributions.Normal(mean, head.log_std.exp())
    loss = -dist.log_prob(actions).sum(-1).mean()
    loss.backward()
    case = {"input": x, "actions": actions, "loss": loss.detach().reshape(1)}
    for name, p in head.named_parameters():
        case["grad." + name] = p.grad.clone()
    case["after.bn.running_mean"] = head.bn.running_mean.clone()
    case["after.bn.running_var"] = head.bn.running_var.clone()
    head.eval()
    with torch.no_grad():
        case["eval_mean"] = head(x)
    save_file({k: v.contiguous() for k, v in case.items()}, os.path.join(out, "case.safetensors"))


if __name__ == "__main__":
    main(sys.argv[1])
