"""PyTorch reference for `mcr bench policy`: the same work at batch 1 (PIL resize 256 → centre
crop 224 → normalise, torchvision ResNet without fc, the BatchNorm-MLP head; for a ViT backbone
(vit-s16, vit-b16, …) timm's VisionTransformer giving the class token after the final norm,
preprocessed as VC-1, whose recipe mcr's generated ViT weights carry: PIL bicubic resize 256 →
centre crop), timed the same way (median / p90 / p99 over N runs after warm-up, per precision and
thread count). fp32 runs eager; int8 is made as `mcr quantize` makes it
(scripts/quantize_encoder.py: PyTorch's static quantisation of a ResNet, dynamic of a ViT, frozen
TorchScript), calibrated on a few synthetic frames. Prints JSON."""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torchvision
from PIL import Image
from torchvision import transforms as T


def percentiles(ms):
    s = sorted(ms)
    rank = lambda p: s[min(len(s), max(1, int(np.ceil(p / 100 * len(s))))) - 1]
    return {"count": len(s), "median_ms": rank(50), "p90_ms": rank(90), "p99_ms": rank(99), "max_ms": s[-1]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--backbone", default="resnet50")
    ap.add_argument("--precision", default="fp32", help="comma-separated: fp32, int8")
    args = ap.parse_args()

    torch.manual_seed(0)
    sys.path.insert(0, str(Path(__file__).parent))
    from quantize_encoder import quantize, quantize_vit, vit_shape

    side, resize = 224, T.Resize(256)
    if args.backbone.startswith("vit-"):
        from timm.models.vision_transformer import VisionTransformer

        dim, depth, heads, side = vit_shape(args.backbone)
        enc = VisionTransformer(img_size=side, patch_size=16, embed_dim=dim, depth=depth, num_heads=heads,
                                num_classes=0, global_pool="token")
        resize, make_int8 = T.Resize(256, interpolation=T.InterpolationMode.BICUBIC), quantize_vit
    else:
        enc = getattr(torchvision.models, args.backbone)(weights=None)
        dim = enc.fc.in_features
        enc.fc = torch.nn.Identity()
        make_int8 = quantize
    enc.eval()
    head = torch.nn.Sequential(
        torch.nn.BatchNorm1d(dim + 16), torch.nn.Linear(dim + 16, 1024), torch.nn.ReLU(),
        torch.nn.Linear(1024, 1024), torch.nn.ReLU(), torch.nn.Linear(1024, 7)).eval()
    pre = T.Compose([resize, T.CenterCrop(side), T.ToTensor(),
                     T.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])])
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    proprio = torch.zeros(1, 16)

    encoders = {}
    for precision in args.precision.split(","):
        if precision == "fp32":
            encoders[precision] = enc
        elif precision == "int8":
            calibration = torch.cat([torch.randn(4, 3, side, side), pre(Image.fromarray(frame)).unsqueeze(0)])
            encoders[precision] = make_int8(enc.state_dict(), args.backbone, calibration)
        else:
            raise SystemExit(f"precision {precision!r}: the reference runs fp32 and int8")

    results = []
    for (precision, enc), threads in [(e, int(t)) for e in encoders.items() for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        stages = {"preprocess": [], "encoder": [], "head": [], "total": []}
        with torch.inference_mode():
            for i in range(args.warmup + args.runs):
                t0 = time.perf_counter()
                x = pre(Image.fromarray(frame)).unsqueeze(0)
                t1 = time.perf_counter()
                f = enc(x)
                t2 = time.perf_counter()
                head(torch.cat([f, proprio], 1)).numpy()
                t3 = time.perf_counter()
                if i >= args.warmup:
                    for k, v in zip(stages, [t1 - t0, t2 - t1, t3 - t2, t3 - t0]):
                        stages[k].append(v * 1e3)
        results.append({"precision": precision, "threads": threads, **{k: percentiles(v) for k, v in stages.items()}})
    print(json.dumps({"device": "Cpu", "backbone": args.backbone, "torch": torch.__version__, "results": results}))


if __name__ == "__main__":
    main()
