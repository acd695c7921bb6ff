"""ViT and learning-from-scratch encoder fixtures for mcr's Rust tests: timm's VisionTransformer
and DrQ-v2's encoder with its actor's trunk (seeded random weights, nothing downloaded) saved in
each release's own layout, with the features and the preprocessed input its authors' code
computes for one picture.

Writes into OUT_DIR, for each release NAME:
  NAME.pth            the checkpoint as its authors publish it:
    vc1_vitb.pth                          {'model': ViT-B + MAE decoder + mask_token, 'epoch', 'args'}
    mae_pretrain_egosoup_vit_small.pth    {'model': ViT-S with 12 heads (MVP's) + MAE decoder}
    mae_pretrain_egosoup_vit_large_256.pth  {'model': ViT-L at 256 pixels}      (only with --large)
    IN_hrp.pth                            {'features': ViT-B, 'model': another module's weights}
    lfs_conv4.pth                         DrQ-v2's convnet and trunk, a bare state_dict
  NAME.input.npy      the authors' preprocessing of image.png: [1, 3, S, S], ImageNet-normalised
  NAME.features.npy   timm's features of that input: the class token after the final norm
  image.png           the 640x480 test picture of encoder_fixture.py

The preprocessing is each release's own code, rewritten with the libraries they call:
  VC-1 (eai-vc vc_models/transforms: vit_transforms)  PIL: Resize(256, BICUBIC), CenterCrop(224)
  MVP (mvp/bc/dataset.py: resize_crop)  float image, lower-centre 448 crop, cv2.resize INTER_LINEAR,
      here torch's interpolate(bilinear, align_corners=False), the same formula for float input
  HRP  Resize((224, 224)) of the [0, 1] tensor, bilinear, antialias=False
  LfS  MCR's Resize(256), CenterCrop(224), then Resize(84), all PIL bilinear (mcr's own recipe:
       the paper does not say how its LfS baseline saw frames)
"""
import argparse
import math
import os
import sys

import numpy as np
import timm
import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision import transforms as T

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from encoder_fixture import make_image  # noqa: E402

torch.set_num_threads(2)
MEAN = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)


def vit(name, seed, **kwargs):
    torch.manual_seed(seed)
    m = timm.create_model(name, pretrained=False, num_classes=0, **kwargs).eval()
    # Random init leaves LayerNorms at identity and biases at zero; move them, so the file's
    # every tensor matters.
    with torch.no_grad():
        for k, p in m.named_parameters():
            if "norm" in k and k.endswith("weight"):
                p.uniform_(0.5, 1.5)
            elif k.endswith("bias"):
                p.normal_(0.0, 0.05)
        m.cls_token.normal_(0.0, 0.5)
    return m


class DrQEncoder(nn.Module):
    """facebookresearch/drqv2 drqv2.py: Encoder.convnet, then Actor.trunk (feature_dim 50)."""

    def __init__(self):
        super().__init__()
        c = 32
        self.convnet = nn.Sequential(nn.Conv2d(3, c, 3, stride=2), nn.ReLU(),
                                     nn.Conv2d(c, c, 3, stride=1), nn.ReLU(),
                                     nn.Conv2d(c, c, 3, stride=1), nn.ReLU(),
                                     nn.Conv2d(c, c, 3, stride=1), nn.ReLU())
        self.trunk = nn.Sequential(nn.Linear(c * 35 * 35, 50), nn.LayerNorm(50), nn.Tanh())

    def forward(self, x):
        return self.trunk(self.convnet(x).flatten(1))


def drq(seed):
    torch.manual_seed(seed)
    m = DrQEncoder().eval()
    with torch.no_grad():
        m.trunk[1].weight.uniform_(0.5, 1.5)
        m.trunk[1].bias.normal_(0.0, 0.05)
    return m


def lfs_input(image):
    t = T.Compose([T.Resize(256), T.CenterCrop(224), T.Resize(84), T.ToTensor(),
                   T.Normalize(MEAN.flatten().tolist(), STD.flatten().tolist())])
    return t(image).unsqueeze(0)


def mae_decoder(width, seed):
    """What MAE's checkpoints carry beside the encoder: mcr must drop every key of it."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)
    d = {"mask_token": r(1, 1, 512), "decoder_embed.weight": r(512, width),
         "decoder_embed.bias": r(512), "decoder_pos_embed": r(1, 197, 512),
         "decoder_norm.weight": r(512), "decoder_norm.bias": r(512),
         "decoder_pred.weight": r(768, 512), "decoder_pred.bias": r(768)}
    for i in range(2):
        d[f"decoder_blocks.{i}.attn.qkv.weight"] = r(1536, 512)
        d[f"decoder_blocks.{i}.mlp.fc1.weight"] = r(2048, 512)
    return d


def vc1_input(image):
    t = T.Compose([T.Resize(256, interpolation=T.InterpolationMode.BICUBIC), T.CenterCrop(224),
                   T.ToTensor(), T.Normalize(MEAN.flatten().tolist(), STD.flatten().tolist())])
    return t(image).unsqueeze(0)


def mvp_input(image, size):
    im = np.array(image).astype(np.float32)
    crop = 448
    x = math.ceil((im.shape[1] - crop) / 2)
    im = im[-crop:, x:x + crop, :]
    t = torch.from_numpy(im).permute(2, 0, 1).unsqueeze(0)
    t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False, antialias=False)
    return (t / 255.0 - MEAN) / STD


def hrp_input(image):
    t = T.ToTensor()(image)
    t = T.Resize((224, 224), interpolation=T.InterpolationMode.BILINEAR, antialias=False)(t)
    return ((t - MEAN) / STD).unsqueeze(0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out_dir")
    ap.add_argument("--large", action="store_true", help="also ViT-L at 256 (a 1.2 GB file)")
    args = ap.parse_args()
    os.makedirs(args.out_dir, exist_ok=True)
    image = make_image(3)
    image.save(os.path.join(args.out_dir, "image.png"))

    releases = [
        ("vc1_vitb", vit("vit_base_patch16_224", 1), "model", True, vc1_input(image)),
        ("mae_pretrain_egosoup_vit_small", vit("vit_small_patch16_224", 2, num_heads=12), "model",
         True, mvp_input(image, 224)),
        ("IN_hrp", vit("vit_base_patch16_224", 3), "features", False, hrp_input(image)),
        ("lfs_conv4", drq(5), None, False, lfs_input(image)),
    ]
    if args.large:
        releases.append(("mae_pretrain_egosoup_vit_large_256",
                         vit("vit_large_patch16_224", 4, img_size=256), "model", False,
                         mvp_input(image, 256)))
    for name, model, key, decoder, x in releases:
        sd = dict(model.state_dict())
        if decoder:
            sd.update(mae_decoder(model.embed_dim, 7))
        ckpt = {key: sd, "epoch": 182, "args": argparse.Namespace(model=name)} if key else sd
        if key == "features":
            ckpt["model"] = {"head.weight": torch.randn(7, 768)}
        torch.save(ckpt, os.path.join(args.out_dir, f"{name}.pth"))
        with torch.no_grad():
            feats = model(x) if key is None else model.forward_features(x)[:, 0]
        np.save(os.path.join(args.out_dir, f"{name}.input.npy"), x.numpy().astype(np.float32))
        np.save(os.path.join(args.out_dir, f"{name}.features.npy"), feats.numpy().astype(np.float32))
        print(name, tuple(x.shape), tuple(feats.shape), file=sys.stderr)


if __name__ == "__main__":
    main()
