"""MTUNet of the paper's section II-A (Fig. 2, Tables I-III), with a width multiplier.

One shared UNet-style backbone (UNet_2x, UNet_1x or MResUNet, padded 3x3 convolutions, 228x228 input)
and three subnets:

* segmentation: the UNet decoder, one lane-line logit per pixel;
* pose: on Block 4, two 3x3 convs, global average pooling, then FC 256 -> 1 (heading, sigmoid) and
  FC 256 -> 3 (road type: left, straight, right; softmax);
* detection: on Block 5 (15x15 with ceil-mode pooling: 228 -> 114 -> 57 -> 29 -> 15), three branches
  of 1, 2 and 3 3x3 convs plus a 1x1 shortcut, then 1x1 convs to 6 channels each (tx, ty, tw, th,
  objectness, class), one anchor per branch (smallest anchor on the branch with the smallest context),
  concatenated to 18 channels.

`width` scales every convolution's filter count (Tables I-III); the FC layers stay at 256 units.
The conventions of the outputs (heading scale, anchor decoding) are in training/README.md and are
stored in the exported ONNX model's metadata (training/export.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

INPUT_SIZE = 228
GRID = 15
NUM_ANCHORS = 3
# heading_rad = HEADING_SCALE_RAD * logit(heading): the pose head's sigmoid sees heading / scale.
HEADING_SCALE_RAD = 0.1
ROAD_TYPES = ("left", "straight", "right")
# Placeholder anchors (w, h in pixels) until k-means on the training boxes replaces them.
DEFAULT_ANCHORS = ((14.0, 11.0), (30.0, 23.0), (62.0, 48.0))

# Table I: filters per block (Block1..Block5; the decoder Blocks 6..9 mirror 4..1).
UNET_FILTERS = {"unet2x": (64, 128, 256, 512, 1024), "unet1x": (32, 64, 128, 256, 512)}
# MResUNet: three chained 3x3 convs and a 1x1 shortcut per block (Table I).
MRES_FILTERS = (
    (8, 17, 26, 51),
    (17, 35, 53, 105),
    (35, 71, 106, 212),
    (71, 142, 213, 426),
    (142, 284, 427, 853),
)
# Tables II and III: pose convs, detection 3x3 / 1x1 / 1x1 / 1x1.
POSE_FILTERS = {"unet2x": 1024, "unet1x": 512, "mresunet": 512}
DET_FILTERS = {"unet2x": (512, 512, 256, 256), "unet1x": (384, 384, 256, 256), "mresunet": (384, 384, 256, 256)}
FC_UNITS = 256


@dataclass
class MTUNetConfig:
    backbone: str = "unet1x"
    width: float = 1.0
    anchors: tuple = DEFAULT_ANCHORS
    heading_scale_rad: float = HEADING_SCALE_RAD
    # Pose subnet pooling: 0 is the paper's global average pooling; G > 0 pools Block 4 to a G x G
    # grid and flattens it, so the heads see *where* the lines and the vanishing point are (a
    # heading of 0.006 rad moves the vanishing point by about 1 px, which global pooling discards).
    pose_grid: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["anchors"] = [list(a) for a in self.anchors]
        return d

    @staticmethod
    def from_dict(d: dict) -> "MTUNetConfig":
        return MTUNetConfig(
            backbone=d["backbone"],
            width=float(d["width"]),
            anchors=tuple(tuple(float(v) for v in a) for a in d["anchors"]),
            heading_scale_rad=float(d.get("heading_scale_rad", HEADING_SCALE_RAD)),
            pose_grid=int(d.get("pose_grid", 0)),
        )


def scaled(c: int, width: float) -> int:
    return max(2, int(round(c * width)))


def conv_bn(cin: int, cout: int, k: int = 3, relu: bool = True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class DoubleConv(nn.Module):
    """UNet block: one or two padded 3x3 convs (Block1 of UNet_2x/1x has one, Table I note a)."""

    def __init__(self, cin: int, cout: int, n: int = 2):
        super().__init__()
        self.body = nn.Sequential(*[conv_bn(cin if i == 0 else cout, cout) for i in range(n)])
        self.out_channels = cout

    def forward(self, x):
        return self.body(x)


class MultiResBlock(nn.Module):
    """MultiResUNet block: three chained 3x3 convs concatenated, plus a 1x1 shortcut."""

    def __init__(self, cin: int, filters: tuple, width: float):
        super().__init__()
        a, b, c, d = (scaled(f, width) for f in filters)
        self.c1 = conv_bn(cin, a)
        self.c2 = conv_bn(a, b)
        self.c3 = conv_bn(b, c)
        self.cat_bn = nn.BatchNorm2d(a + b + c)
        self.shortcut = conv_bn(cin, a + b + c, k=1, relu=False)
        self.out_bn = nn.BatchNorm2d(a + b + c)
        # Table I's 1x1 filter count equals a+b+c (up to rounding); the 1x1 conv is the shortcut.
        self.out_channels = a + b + c
        del d

    def forward(self, x):
        y1 = self.c1(x)
        y2 = self.c2(y1)
        y3 = self.c3(y2)
        y = self.cat_bn(torch.cat([y1, y2, y3], 1))
        return F.relu(self.out_bn(y + self.shortcut(x)))


class ResPath(nn.Module):
    """MultiResUNet's skip path: `length` 3x3 convs each with a 1x1 shortcut."""

    def __init__(self, cin: int, c: int, length: int):
        super().__init__()
        self.convs = nn.ModuleList([conv_bn(cin if i == 0 else c, c, 3, relu=False) for i in range(length)])
        self.shorts = nn.ModuleList([conv_bn(cin if i == 0 else c, c, 1, relu=False) for i in range(length)])

    def forward(self, x):
        for conv, short in zip(self.convs, self.shorts):
            x = F.relu(conv(x) + short(x))
        return x


def crop_to(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    # Up-convolution doubles 15 -> 30 and 29 -> 58; the skip maps are 29 and 57 (ceil-mode pooling).
    return x[:, :, : ref.shape[2], : ref.shape[3]]


class Backbone(nn.Module):
    """Encoder Blocks 1-5 and decoder Blocks 6-9; returns block4, block5 and the decoder output."""

    def __init__(self, kind: str, width: float):
        super().__init__()
        self.kind = kind
        enc, dec, ups, paths = [], [], [], []
        if kind in UNET_FILTERS:
            f = [scaled(c, width) for c in UNET_FILTERS[kind]]
            cin = 3
            for i, c in enumerate(f):
                enc.append(DoubleConv(cin, c, n=1 if i == 0 else 2))
                cin = c
            chans = f
            for i in (3, 2, 1, 0):
                ups.append(nn.ConvTranspose2d(cin, f[i], 2, stride=2))
                dec.append(DoubleConv(2 * f[i], f[i]))
                paths.append(nn.Identity())
                cin = f[i]
        elif kind == "mresunet":
            cin = 3
            chans = []
            for filt in MRES_FILTERS:
                blk = MultiResBlock(cin, filt, width)
                enc.append(blk)
                cin = blk.out_channels
                chans.append(cin)
            # As MultiResUNet: up-convolutions and ResPaths of 32, 64, 128, 256 filters (x width).
            f = [scaled(c, width) for c in UNET_FILTERS["unet1x"][:4]]
            for i, length in zip((3, 2, 1, 0), (1, 2, 3, 4)):
                ups.append(nn.ConvTranspose2d(cin, f[i], 2, stride=2))
                paths.append(ResPath(chans[i], f[i], length))
                blk = MultiResBlock(2 * f[i], MRES_FILTERS[i], width)
                dec.append(blk)
                cin = blk.out_channels
        else:
            raise ValueError(f"unknown backbone {kind!r}: expected unet2x, unet1x or mresunet")
        self.enc = nn.ModuleList(enc)
        self.dec = nn.ModuleList(dec)
        self.ups = nn.ModuleList(ups)
        self.paths = nn.ModuleList(paths)
        self.channels = chans  # per encoder block
        self.out_channels = cin

    def forward(self, x, depth: int = 5, decode: bool = True):
        """depth: encoder blocks to run (4 is enough for the pose subnet); decode: run Blocks 6-9."""
        skips = []
        for i, blk in enumerate(self.enc[:depth]):
            if i > 0:
                x = F.max_pool2d(x, 2, ceil_mode=True)
            x = blk(x)
            skips.append(x)
        block4 = skips[3]
        block5 = skips[4] if depth >= 5 else None
        if not decode or block5 is None:
            return block4, block5, None
        for j, (up, path, blk) in enumerate(zip(self.ups, self.paths, self.dec)):
            skip = path(skips[3 - j])
            x = crop_to(up(x), skip)
            x = blk(torch.cat([skip, x], 1))
        return block4, block5, x


class PoseSubnet(nn.Module):
    """Table II: two 3x3 convs, GAP, FC 256 -> 1 (heading) and FC 256 -> 3 (road type).

    With `grid` > 0 the pooling keeps position: Block 4 (29 x 29) is average-pooled to grid x grid
    cells (a fixed kernel and stride, so the ONNX graph has no adaptive pooling) and flattened."""

    def __init__(self, cin: int, filters: int, grid: int = 0):
        super().__init__()
        self.grid = grid
        self.convs = nn.Sequential(conv_bn(cin, filters), conv_bn(filters, filters))
        feat = filters * grid * grid if grid else filters
        self.fc_heading = nn.Sequential(nn.Linear(feat, FC_UNITS), nn.ReLU(inplace=True), nn.Linear(FC_UNITS, 1))
        self.fc_road = nn.Sequential(nn.Linear(feat, FC_UNITS), nn.ReLU(inplace=True), nn.Linear(FC_UNITS, 3))

    def forward(self, x):
        y = self.convs(x)
        if self.grid:
            n = y.shape[-1]
            stride = n // self.grid
            k = n - stride * (self.grid - 1)
            g = torch.flatten(F.avg_pool2d(y, k, stride), 1)
        else:
            g = y.mean(dim=(2, 3))
        return self.fc_heading(g), self.fc_road(g)


class DetBranch(nn.Module):
    def __init__(self, cin: int, n3x3: int, f3: int, f1: int, f2: int, f3b: int):
        super().__init__()
        self.context = nn.Sequential(*[conv_bn(cin if i == 0 else f3, f3) for i in range(n3x3)])
        self.shortcut = conv_bn(cin, f1, k=1, relu=False)
        assert f1 == f3
        self.head = nn.Sequential(conv_bn(f3, f2, 1), conv_bn(f2, f3b, 1), nn.Conv2d(f3b, 6, 1))

    def forward(self, x):
        return self.head(F.relu(self.context(x) + self.shortcut(x)))


class DetSubnet(nn.Module):
    """Table III: three branches (1, 2, 3 consecutive 3x3 convs), 6 channels each, concatenated."""

    def __init__(self, cin: int, filters: tuple, width: float):
        super().__init__()
        f3, f1, f2, f3b = (scaled(c, width) for c in filters)
        self.branches = nn.ModuleList([DetBranch(cin, n, f3, f3, f2, f3b) for n in (1, 2, 3)])
        # A low initial objectness: almost every cell is background (the YOLO prior trick).
        for b in self.branches:
            last = b.head[-1]
            nn.init.normal_(last.weight, std=0.01)
            with torch.no_grad():
                last.bias.zero_()
                last.bias[4] = -4.0

    def forward(self, x):
        return torch.cat([b(x) for b in self.branches], 1)


class MTUNet(nn.Module):
    """The whole network; forward returns raw heads (logits) as a dict, for the losses."""

    def __init__(self, cfg: MTUNetConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg.backbone, cfg.width)
        ch = self.backbone.channels
        self.seg_head = nn.Conv2d(self.backbone.out_channels, 1, 1)
        self.pose = PoseSubnet(ch[3], scaled(POSE_FILTERS[cfg.backbone], cfg.width), cfg.pose_grid)
        self.det = DetSubnet(ch[4], DET_FILTERS[cfg.backbone], cfg.width)
        self.register_buffer("anchors", torch.tensor(cfg.anchors, dtype=torch.float32))
        # Mild prior: lane pixels are a few percent of the image.
        nn.init.constant_(self.seg_head.bias, -3.0)

    def set_anchors(self, anchors) -> None:
        anchors = sorted((tuple(float(v) for v in a) for a in anchors), key=lambda a: a[0] * a[1])
        self.cfg.anchors = tuple(anchors)
        self.anchors.copy_(torch.tensor(anchors, dtype=torch.float32))

    def forward(self, image: torch.Tensor, heads: tuple = ("seg", "pose", "det")) -> dict:
        """Raw heads; `heads` leaves out the parts a training stage does not need."""
        need5 = "det" in heads or "seg" in heads
        block4, block5, dec = self.backbone(image, depth=5 if need5 else 4, decode="seg" in heads)
        out = {}
        if "seg" in heads:
            out["lane_logits"] = self.seg_head(dec)
        if "pose" in heads:
            out["heading_logit"], out["road_logits"] = self.pose(block4)
        if "det" in heads:
            out["detections"] = self.det(block5)
        return out

    def stage_modules(self, heads: tuple) -> list:
        """The modules a stage trains: the encoder blocks its heads use, and those heads."""
        mods = list(self.backbone.enc[:4]) + [self.pose]
        if "det" in heads or "seg" in heads:
            mods.append(self.backbone.enc[4])
        if "det" in heads:
            mods.append(self.det)
        if "seg" in heads:
            mods += [self.backbone.ups, self.backbone.paths, self.backbone.dec, self.seg_head]
        return mods


class ContractModel(nn.Module):
    """The model contract of DESIGN.md ("Perception"): what the ONNX file computes.

    image float32 [N,3,228,228] RGB in [0,1] -> lane_logits [N,1,228,228] (pre-sigmoid),
    heading [N,1] (sigmoid; rad = scale * logit), road_type [N,3] (softmax: left, straight, right),
    detections [N,18,15,15] (raw: anchor a owns channels 6a..6a+5 = tx, ty, tw, th, obj, cls).
    """

    def __init__(self, net: MTUNet):
        super().__init__()
        self.net = net

    def forward(self, image):
        out = self.net(image)
        return (
            out["lane_logits"],
            torch.sigmoid(out["heading_logit"]),
            torch.softmax(out["road_logits"], dim=1),
            out["detections"],
        )


OUTPUT_NAMES = ("lane_logits", "heading", "road_type", "detections")


def heading_to_target(heading_rad: torch.Tensor, scale: float = HEADING_SCALE_RAD) -> torch.Tensor:
    """The pose head's sigmoid target for a heading in radians."""
    return torch.sigmoid(heading_rad / scale)


def heading_from_output(h: torch.Tensor, scale: float = HEADING_SCALE_RAD) -> torch.Tensor:
    """Radians from the model's `heading` output in (0, 1)."""
    h = h.clamp(1e-6, 1 - 1e-6)
    return scale * torch.log(h / (1 - h))


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def count_macs(net: MTUNet, size: int = INPUT_SIZE) -> int:
    """Multiply-accumulates of one frame: convs, transposed convs and linear layers (BN folded)."""
    macs = 0
    hooks = []

    def conv_hook(m, inp, out):
        nonlocal macs
        k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
        macs += out.shape[1] * out.shape[2] * out.shape[3] * k

    def tconv_hook(m, inp, out):
        nonlocal macs
        x = inp[0]
        macs += x.shape[1] * x.shape[2] * x.shape[3] * m.out_channels * m.kernel_size[0] * m.kernel_size[1]

    def lin_hook(m, inp, out):
        nonlocal macs
        macs += m.in_features * m.out_features

    for m in net.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.ConvTranspose2d):
            hooks.append(m.register_forward_hook(tconv_hook))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(lin_hook))
    was_training = net.training
    net.eval()
    with torch.no_grad():
        net(torch.zeros(1, 3, size, size))
    net.train(was_training)
    for h in hooks:
        h.remove()
    return macs


def build(backbone: str = "unet1x", width: float = 1.0, anchors=DEFAULT_ANCHORS, seed: int | None = 0,
          pose_grid: int = 0) -> MTUNet:
    if seed is not None:
        torch.manual_seed(seed)
    return MTUNet(MTUNetConfig(backbone=backbone, width=width, anchors=tuple(tuple(a) for a in anchors),
                               pose_grid=pose_grid))


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="Print parameters and MACs of MTUNet variants (Table VI).")
    p.add_argument("--backbone", default="unet1x", choices=["unet2x", "unet1x", "mresunet"])
    p.add_argument("--width", type=float, default=1.0)
    a = p.parse_args()
    torch.set_num_threads(1)
    net = build(a.backbone, a.width)
    parts = {
        "backbone+seg": count_params(net.backbone) + count_params(net.seg_head),
        "pose": count_params(net.pose),
        "det": count_params(net.det),
    }
    print(f"{a.backbone} width {a.width}: params {count_params(net)/1e6:.3f} M "
          f"({', '.join(f'{k} {v/1e6:.3f} M' for k, v in parts.items())}), MACs {count_macs(net)/1e9:.3f} G")
