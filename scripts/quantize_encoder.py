"""Post-training int8 quantisation of an mcr encoder file, with PyTorch's own tooling. A ViT
(BACKBONE vit-…, timm's layout) is quantised dynamically, PyTorch's standard for transformers:
every Linear layer's weights int8 per output channel, each activation's range taken as it arrives, the
attention's softmax, GELU and LayerNorms in fp32; its first FP32_BLOCKS transformer blocks stay
fp32 (their rounding grows through every block after them) and the frames only trace the module. A ResNet is quantised statically:
BatchNorm folded into each convolution, per-channel int8 weights, activation ranges calibrated on
the frames given (already preprocessed exactly as the runtime does it), then scripted, frozen and
saved as TorchScript for libtorch's x86 int8 kernels. The trunk runs in int8 but for its last
FP32_BLOCKS residual blocks (0 to 2); the output is dequantised before the global average pool, so
the features are averages of 49 values in fp32 rather than one more 8-bit rounding over the whole
activation range (measured on stand-in lift demos: the head's actions R² 0.968 → 0.997 against
fp32 in this script's own check, at no cost in time). `mcr quantize` runs this file (it is built
into the binary) and then decides in Rust, on held-out frames, whether the result may run;
scripts/bench_policy_reference.py imports `quantize` so the Python reference is made the same way.

usage: quantize_encoder.py ENCODER.safetensors BACKBONE CALIBRATION.npy OUT.pt [FP32_BLOCKS]
  CALIBRATION.npy: float32 [N, 3, S, S] preprocessed as the encoder's family does (S = 224, or the
  ViT's side)
Prints one JSON line: torch version, engine, frames, seconds.
"""
import json
import sys
import time
import warnings

import numpy as np
import torch
from torch import nn
from torchvision.models import quantization as qm
from torchvision.models.quantization.resnet import QuantizableBasicBlock, QuantizableResNet

# torch.ao.quantization's eager mode warns on every call that torchao is its successor; it is
# still PyTorch's own, supported path for a TorchScript module that libtorch can load.
warnings.filterwarnings("ignore", message=".*migrate.*|.*torchao.*|.*deprecat.*")

ENGINE = "x86"
BATCH = 8


def quantizable(backbone):
    if backbone == "resnet34":
        return QuantizableResNet(QuantizableBasicBlock, [3, 4, 6, 3])
    return getattr(qm, backbone)(weights=None, quantize=False)


class Trunk(nn.Module):
    """The fused quantisable ResNet's layers: int8 between the stubs, then `fp32_tail` residual
    blocks in fp32 (BatchNorm folded all the same), pooled in fp32."""

    def __init__(self, resnet, fp32_tail):
        super().__init__()
        blocks = [block for layer in (resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4) for block in layer]
        cut = len(blocks) - fp32_tail
        self.quant = torch.ao.quantization.QuantStub()
        self.body = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool, *blocks[:cut])
        self.dequant = torch.ao.quantization.DeQuantStub()
        self.tail = nn.Sequential(*blocks[cut:])

    def forward(self, x):
        x = self.tail(self.dequant(self.body(self.quant(x))))
        return torch.flatten(nn.functional.adaptive_avg_pool2d(x, 1), 1)


def quantize(state, backbone, frames, fp32_tail=0):
    """The int8 TorchScript module of torchvision-named fp32 weights `state` (no fc),
    calibrated on `frames` (a float32 tensor [N, 3, 224, 224])."""
    torch.backends.quantized.engine = ENGINE
    model = quantizable(backbone)
    model.fc = torch.nn.Identity()
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise SystemExit(f"the encoder file is not a torchvision {backbone} trunk: missing {missing[:5]}, unexpected {unexpected[:5]}")
    model.eval()
    model.fuse_model(is_qat=False)
    model = Trunk(model, fp32_tail).eval()
    model.qconfig = torch.ao.quantization.get_default_qconfig(ENGINE)
    model.tail.qconfig = None
    torch.ao.quantization.prepare(model, inplace=True)
    with torch.inference_mode():
        for i in range(0, len(frames), BATCH):
            model(frames[i : i + BATCH])
    torch.ao.quantization.convert(model, inplace=True)
    return torch.jit.freeze(torch.jit.script(model.eval()))


# mcr's ViT backbones (src/weights/backbone.rs): width, depth and timm's head count per size.
VIT_SIZES = {"s": (384, 12, 6), "b": (768, 12, 12), "l": (1024, 24, 16)}


def vit_shape(backbone):
    """(width, depth, heads, side) of an mcr ViT name: vit-{s,b,l}16[-SIDE][-hHEADS]."""
    parts = backbone.split("-")
    width, depth, heads = VIT_SIZES[parts[1][0]]
    side = 224
    for part in parts[2:]:
        if part.startswith("h"):
            heads = int(part[1:])
        else:
            side = int(part)
    return width, depth, heads, side


def quantize_vit(state, backbone, frames, fp32_blocks=0):
    """The dynamically quantised TorchScript module of timm-named fp32 ViT weights `state`: the
    class token after the final norm, as mcr's fp32 ViT gives it."""
    from timm.models.vision_transformer import VisionTransformer

    torch.backends.quantized.engine = ENGINE
    width, depth, heads, side = vit_shape(backbone)
    model = VisionTransformer(img_size=side, patch_size=16, embed_dim=width, depth=depth, num_heads=heads,
                              mlp_ratio=4.0, qkv_bias=True, num_classes=0, global_pool="token")
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise SystemExit(f"the encoder file is not a timm {backbone}: missing {missing[:5]}, unexpected {unexpected[:5]}")
    model.eval()
    kept = tuple(f"blocks.{i}." for i in range(fp32_blocks))
    per_channel = torch.ao.quantization.per_channel_dynamic_qconfig
    linears = {name: per_channel for name, m in model.named_modules() if isinstance(m, nn.Linear) and not name.startswith(kept)}
    model = torch.ao.quantization.quantize_dynamic(model, linears, dtype=torch.qint8)
    with torch.inference_mode(False), torch.no_grad():
        traced = torch.jit.trace(model, frames[:1], check_trace=False)
    return torch.jit.freeze(traced.eval())


def main():
    if len(sys.argv) not in (5, 6):
        raise SystemExit(__doc__)
    encoder, backbone, calibration, out = sys.argv[1:5]
    fp32_blocks = int(sys.argv[5]) if len(sys.argv) == 6 else 0
    from safetensors.torch import load_file

    started = time.monotonic()
    frames = torch.from_numpy(np.load(calibration))
    side = vit_shape(backbone)[3] if backbone.startswith("vit-") else 224
    if frames.dtype != torch.float32 or frames.dim() != 4 or tuple(frames.shape[1:]) != (3, side, side):
        raise SystemExit(f"{calibration}: {frames.dtype} {tuple(frames.shape)}, expected float32 [N, 3, {side}, {side}]")
    make = quantize_vit if backbone.startswith("vit-") else quantize
    module = make(load_file(encoder), backbone, frames, fp32_blocks)
    torch.jit.save(module, out)
    print(json.dumps({"torch": torch.__version__, "engine": ENGINE, "frames": len(frames), "fp32_blocks": fp32_blocks, "seconds": time.monotonic() - started}))


if __name__ == "__main__":
    main()
