"""Encoder fixtures for mcr's Rust tests, made with PyTorch and torchvision as the reference.

Writes into OUT_DIR:
  state_dict.pth      torch.save(model.state_dict()) of a seeded ResNet-50, as MCR releases it
                      (an OrderedDict with num_batches_tracked; conv1.weight is a non-contiguous view)
  r3m.pt              the same weights as an R3M checkpoint ({'r3m': {'module.convnet.*': ...}, ...})
  resnet18.safetensors, resnet34.safetensors   seeded ResNet-18/34 state_dicts in safetensors
  half.pth            the ResNet-50 state_dict in float16
  missing.pth, wrong_shape.pth, evil.pth, legacy.pth   broken inputs
  image.png           a 640x480 test picture
  image_341x256.png   the same picture already at the size Resize(256) gives, so no resampling runs
  features50.npy, features18.npy, features34.npy, features50_half.npy, features50_341x256.npy   PyTorch's features for image.png, through
                      torchvision's own preprocessing (Resize 256, CenterCrop 224, ImageNet normalise)
"""
import collections
import os
import sys

import numpy as np
import torch
import torchvision
from PIL import Image
from safetensors.torch import save_file
from torchvision import transforms as T

torch.set_num_threads(2)


def make_model(arch, seed):
    torch.manual_seed(seed)
    m = getattr(torchvision.models, arch)(weights=None)
    m.fc = torch.nn.Identity()
    # Give BatchNorm real statistics and affine terms, so eval-mode BN is far from identity.
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.momentum = None
            with torch.no_grad():
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.normal_(0.0, 0.1)
    m.train()
    with torch.no_grad():
        for _ in range(2):
            m(torch.randn(4, 3, 224, 224))
    return m.eval()


def make_image(seed):
    rng = np.random.default_rng(seed)
    h, w = 480, 640
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 / w, y * 255 / h, (x + y) % 256], axis=-1).astype(np.float64)
    for _ in range(12):
        x0, y0 = rng.integers(0, w - 80), rng.integers(0, h - 80)
        img[y0:y0 + rng.integers(20, 80), x0:x0 + rng.integers(20, 80)] = rng.integers(0, 256, 3)
    img += rng.normal(0, 8, img.shape)
    return Image.fromarray(np.clip(img, 0, 255).astype(np.uint8), "RGB")


PREPROCESS = T.Compose([
    T.Resize(256),
    T.CenterCrop(224),
    T.ToTensor(),
    T.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225]),
])


def features(model, image):
    with torch.no_grad():
        return model(PREPROCESS(image).unsqueeze(0)).numpy().astype(np.float32)


class Evil:
    """Unpickling this with Python's pickle would run a shell command."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def main(out):
    os.makedirs(out, exist_ok=True)
    image = make_image(7)
    image.save(os.path.join(out, "image.png"))

    m50 = make_model("resnet50", 0)
    sd = m50.state_dict()
    w = sd["conv1.weight"]
    sd["conv1.weight"] = w.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)
    assert not sd["conv1.weight"].is_contiguous()
    torch.save(sd, os.path.join(out, "state_dict.pth"))
    np.save(os.path.join(out, "features50.npy"), features(m50, image))
    exact = image.resize((341, 256))
    exact.save(os.path.join(out, "image_341x256.png"))
    np.save(os.path.join(out, "features50_341x256.npy"), features(m50, exact))

    r3m = collections.OrderedDict(("module.convnet." + k, v) for k, v in sd.items())
    r3m["module.lang_enc.proj.weight"] = torch.randn(16, 8)
    r3m["module.lang_rew.0.weight"] = torch.randn(4, 16)
    torch.save({"r3m": r3m, "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]}},
               os.path.join(out, "r3m.pt"))

    half = collections.OrderedDict((k, v.half() if v.is_floating_point() else v) for k, v in sd.items())
    torch.save(half, os.path.join(out, "half.pth"))
    m50_half = make_model("resnet50", 0)
    m50_half.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in half.items()})
    np.save(os.path.join(out, "features50_half.npy"), features(m50_half.eval(), image))

    missing = collections.OrderedDict(sd)
    del missing["layer4.2.bn3.weight"]
    torch.save(missing, os.path.join(out, "missing.pth"))
    wrong = collections.OrderedDict(sd)
    wrong["conv1.weight"] = torch.zeros(64, 3, 5, 5)
    torch.save(wrong, os.path.join(out, "wrong_shape.pth"))
    torch.save({"conv1.weight": Evil(os.path.join(out, "PWNED"))}, os.path.join(out, "evil.pth"))
    torch.save(sd, os.path.join(out, "legacy.pth"), _use_new_zipfile_serialization=False)

    for arch, seed in [("resnet18", 1), ("resnet34", 2)]:
        m = make_model(arch, seed)
        save_file({k: v.contiguous() for k, v in m.state_dict().items()}, os.path.join(out, f"{arch}.safetensors"))
        np.save(os.path.join(out, f"features{arch[6:]}.npy"), features(m, image))


if __name__ == "__main__":
    main(sys.argv[1])
