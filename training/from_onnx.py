"""Rebuild a training checkpoint (model.pt) from an exported MTUNet ONNX file, so that a fine-tune
can start from a shipped model whose checkpoint is gone.

    python training/from_onnx.py --onnx models/mtunet-compact.onnx --out runs/from-onnx/model.pt

The export folds every BatchNorm into the conv before it (ONNX Runtime's eval graph), so the
running statistics are not in the file. The checkpoint gets the folded conv weights and
BatchNorms that are the identity plus the folded bias (weight 1, bias b, running mean 0, running
variance 1 - eps): in eval mode it computes what the ONNX file computes, which this script checks
against ONNX Runtime before writing; then the lane head's calibration shift (train.py's
calibrate_lane, its threshold in the file's vpd.training) is taken out again. Fine-tune it with `train.py --freeze-bn` (BatchNorms kept in
eval mode, their affine parameters trained): batch statistics would change the function at once.

The ONNX graph's Conv nodes are in the order the traced forward ran them, so they are matched to
the model's Conv2d modules in the order a forward pass calls them, each pair checked by shape.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
import onnx
import torch
import torch.nn as nn
from onnx import numpy_helper

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import export as export_mod  # noqa: E402
import mtunet  # noqa: E402
import train  # noqa: E402
from quantize import session  # noqa: E402


def meta(model: onnx.ModelProto) -> dict:
    return {p.key: p.value for p in model.metadata_props}


def conv_bn_pairs(net: nn.Module) -> dict:
    """Each Conv2d followed by a BatchNorm2d in the same Sequential -> that BatchNorm."""
    pairs = {}
    for m in net.modules():
        if isinstance(m, nn.Sequential):
            kids = list(m.children())
            for a, b in zip(kids, kids[1:]):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    pairs[a] = b
    return pairs


def call_order(net: nn.Module) -> list:
    """The Conv2d modules in the order a full forward pass calls them."""
    order = []
    hooks = [m.register_forward_hook(lambda mod, i, o: order.append(mod))
             for m in net.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        net(torch.zeros(1, 3, 228, 228))
    for h in hooks:
        h.remove()
    return order


def rebuild(path: str) -> mtunet.MTUNet:
    model = onnx.load(path)
    md = meta(model)
    net = mtunet.build(md.get("vpd.backbone", "unet1x"), float(md.get("vpd.width", "0.125")), seed=0,
                       pose_grid=int(md.get("vpd.pose_grid", "0")))
    if "vpd.anchors_px" in md:
        net.set_anchors(json.loads(md["vpd.anchors_px"]))
    if "vpd.heading_scale_rad" in md:
        net.cfg.heading_scale_rad = float(md["vpd.heading_scale_rad"])
    net.eval()
    init = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    # The exporter shares identical tensors: a weight may reach its Conv through an Identity node.
    for n in model.graph.node:
        if n.op_type == "Identity" and n.input[0] in init:
            init.setdefault(n.output[0], init[n.input[0]])
    # Weights still under their module's name (ConvTranspose, Linear, convs without BatchNorm).
    sd = net.state_dict()
    named = {k[len("net."):]: v for k, v in init.items() if k.startswith("net.")}
    unknown = [k for k in named if k not in sd]
    if unknown:
        raise SystemExit(f"{path}: initializers that the model does not have: {unknown[:5]}")
    pairs = conv_bn_pairs(net)
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    order = call_order(net)
    if len(convs) != len(order):
        raise SystemExit(f"{path}: {len(convs)} Conv nodes, the model calls {len(order)} Conv2d modules")
    with torch.no_grad():
        for k, v in named.items():
            sd[k].copy_(torch.from_numpy(np.array(v)))
        for node, conv in zip(convs, order):
            w = init[node.input[1]]
            b = init[node.input[2]] if len(node.input) > 2 else np.zeros(w.shape[0], np.float32)
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise SystemExit(f"{path}: Conv node {node.name} has weight {w.shape}, its module {conv.weight.shape}")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            bn = pairs.get(conv)
            if bn is None:
                conv.bias.copy_(torch.from_numpy(np.array(b)))
            else:
                bn.weight.fill_(1.0)
                bn.bias.copy_(torch.from_numpy(np.array(b)))
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
    return net


def check(net: mtunet.MTUNet, path: str, seed: int = 0) -> float:
    """Largest difference of any output between the checkpoint and ONNX Runtime on two images."""
    sess = session(path, 1)
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.random((1, 3, 228, 228)), np.full((1, 3, 228, 228), 0.5)]).astype(np.float32)
    want = sess.run(None, {sess.get_inputs()[0].name: x})
    with torch.no_grad():
        got = mtunet.ContractModel(net).eval()(torch.from_numpy(x))
    return max(float(np.abs(g.numpy() - w).max()) for g, w in zip(got, want))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--onnx", required=True)
    p.add_argument("--out", required=True, help="model.pt to write")
    p.add_argument("--tol", type=float, default=1e-3, help="largest output difference accepted")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    net = rebuild(a.onnx)
    err = check(net, a.onnx)
    print(f"{a.onnx}: rebuilt; largest output difference against ONNX Runtime {err:.2e}")
    if not err <= a.tol:
        raise SystemExit(f"{a.onnx}: the rebuilt model differs by {err:.2e} (> {a.tol}): not written")
    # train.py folded -logit(threshold) into the lane head's bias after training (calibrate_lane);
    # undone, the fine-tune starts where the training's loss left it, and calibrates again.
    thr = json.loads(meta(onnx.load(a.onnx)).get("vpd.training", "{}")).get("lane_threshold")
    if thr:
        with torch.no_grad():
            net.seg_head.bias += math.log(thr / (1 - thr))
        print(f"lane calibration {thr} undone")
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    summary = {"from_onnx": os.path.basename(a.onnx), "sha256": export_mod.sha256(a.onnx), "max_output_diff": err,
               "lane_calibration_undone": thr}
    train.save_checkpoint(net, a.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
