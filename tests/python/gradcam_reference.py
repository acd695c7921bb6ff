"""Grad-CAM reference for mcr's centricity, computed the way pytorch-grad-cam computes it:
forward and backward hooks on torchvision's ResNet `layer4`, channel weights = the spatial mean
of the gradient, map = ReLU of the weighted sum, bilinear upsampling to the input size
(align_corners=False), scaled to a maximum of 1. BACKBONE conv4 is the learning-from-scratch
net (DrQ-v2's module, tests/python/vit_fixture.py): hooks on its convnet's output, features its
trunk's, the map upsampled to the 224² crop its 84² input was shrunk from. BACKBONE vit-… is
timm's VisionTransformer (class token after the final norm), hooked at blocks[-1].norm1 with
the patch tokens put on their grid, as pytorch-grad-cam does for ViTs. The target is the
L2 norm of the pooled features (the fc is an Identity), mcr's stated scalar for a bare encoder; with --head, the L2
norm of a BC head's output (BatchNorm1d in eval mode → Linear → ReLU → Linear → ReLU → Linear,
mcr's names) on [features ‖ PROPRIO], mcr's scalar for a policy.

Usage: gradcam_reference.py ENCODER.safetensors BACKBONE INPUT.npy OUT.npy [--head HEAD.safetensors PROPRIO.npy]
  INPUT.npy is a preprocessed [1, 3, 224, 224] float32 batch ([1, 3, 84, 84] for conv4); PROPRIO.npy the normalised
  [1, 16] proprioception; OUT.npy gets the [224, 224] map.
"""
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import torchvision
from safetensors.torch import load_file

torch.set_num_threads(2)


class Head(torch.nn.Module):
    """The head's layers, sized from its file."""

    def __init__(self, state):
        super().__init__()
        inputs, hidden, actions = state["fc1.weight"].shape[1], state["fc1.weight"].shape[0], state["fc3.weight"].shape[0]
        self.bn = torch.nn.BatchNorm1d(inputs)
        self.fc1 = torch.nn.Linear(inputs, hidden)
        self.fc2 = torch.nn.Linear(hidden, hidden)
        self.fc3 = torch.nn.Linear(hidden, actions)
        self.log_std = torch.nn.Parameter(torch.zeros(actions))
        self.load_state_dict(state, strict=False)

    def forward(self, x):
        return self.fc3(torch.relu(self.fc2(torch.relu(self.fc1(self.bn(x))))))


def main(encoder, backbone, input_path, out_path, head_path=None, proprio_path=None):
    state = load_file(encoder)
    grid = None
    if backbone == "conv4":
        from vit_fixture import DrQEncoder
        model, last = DrQEncoder(), lambda m: m.convnet
    elif backbone.startswith("vit-"):
        sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
        from quantize_encoder import vit_shape
        from timm.models.vision_transformer import VisionTransformer
        width, depth, heads, side = vit_shape(backbone)
        model = VisionTransformer(img_size=side, patch_size=16, embed_dim=width, depth=depth, num_heads=heads,
                                  num_classes=0, global_pool="token")
        last, grid = (lambda m: m.blocks[-1].norm1), side // 16
    else:
        model, last = getattr(torchvision.models, backbone)(weights=None), lambda m: m.layer4
        model.fc = torch.nn.Identity()
    model.load_state_dict(state, strict=False)
    missing = set(model.state_dict()) - set(state) - {k for k in model.state_dict() if k.endswith("num_batches_tracked")}
    assert not missing, f"the encoder file lacks {sorted(missing)[:5]}"
    model.eval()
    saved = {}
    last(model).register_forward_hook(lambda m, i, o: saved.update(act=o))
    last(model).register_full_backward_hook(lambda m, gi, go: saved.update(grad=go[0]))
    x = torch.from_numpy(np.load(input_path)).float()
    features = model(x)
    if head_path is None:
        score = features.norm()
    else:
        head = Head(load_file(head_path)).eval()
        proprio = torch.from_numpy(np.load(proprio_path)).float()
        score = head(torch.cat([features, proprio], dim=1)).norm()
    score.backward()
    act, grad = saved["act"].detach(), saved["grad"].detach()
    if grid is not None:
        # pytorch-grad-cam's reshape_transform for ViTs: the patch tokens on their grid.
        on_grid = lambda t: t[:, 1:, :].reshape(t.size(0), grid, grid, t.size(2)).permute(0, 3, 1, 2)
        act, grad = on_grid(act), on_grid(grad)
    weights = grad.mean(dim=(2, 3), keepdim=True)
    cam = F.relu((weights * act).sum(dim=1, keepdim=True))
    cam = F.interpolate(cam, size=(224, 224), mode="bilinear", align_corners=False)
    peak = cam.max()
    if peak > 0:
        cam = cam / peak
    np.save(out_path, cam[0, 0].numpy().astype(np.float32))


if __name__ == "__main__":
    head = sys.argv[sys.argv.index("--head") + 1 : sys.argv.index("--head") + 3] if "--head" in sys.argv else []
    main(*sys.argv[1:5], *head)
