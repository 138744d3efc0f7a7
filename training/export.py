"""Export an MTUNet to ONNX with the model contract of DESIGN.md, and check it with onnxruntime.

    python training/export.py --checkpoint runs/x/model.pt --out models/mtunet-compact.onnx
    python training/export.py --untrained --width 0.125 --out /tmp/m.onnx   # seeded, untrained

The ONNX file carries the decoding conventions in its metadata_props (see training/README.md):
anchors, grid, heading scale, road-type order, output layout. They are appended to the ModelProto as
raw protobuf fields, so the `onnx` Python package is not needed.
"""
from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import os
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import mtunet  # noqa: E402

OPSET = 17
CONTRACT_VERSION = "1"


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(field: int, payload: bytes) -> bytes:
    return _varint((field << 3) | 2) + _varint(len(payload)) + payload


def metadata_bytes(props: dict) -> bytes:
    """ModelProto.metadata_props (field 14) entries: StringStringEntryProto {key = 1; value = 2}."""
    out = b""
    for k, v in props.items():
        entry = _len_field(1, k.encode()) + _len_field(2, str(v).encode())
        out += _len_field(14, entry)
    return out


def contract_metadata(net: mtunet.MTUNet, extra: dict | None = None) -> dict:
    cfg = net.cfg
    anchors = [[round(float(w), 3), round(float(h), 3)] for w, h in net.anchors.tolist()]
    props = {
        "vpd.contract_version": CONTRACT_VERSION,
        "vpd.backbone": cfg.backbone,
        "vpd.width": f"{cfg.width:g}",
        "vpd.input": "image float32 [N,3,228,228] RGB in [0,1], NCHW",
        "vpd.lane_logits": "pre-sigmoid logit per pixel that it lies on an ego-lane line; lane if > 0 (p > 0.5)",
        "vpd.heading": "sigmoid output h in (0,1); heading_rad = heading_scale_rad * ln(h / (1 - h)); positive counter-clockwise",
        "vpd.heading_scale_rad": f"{cfg.heading_scale_rad:g}",
        "vpd.road_type": "softmax probabilities, order: left,straight,right",
        "vpd.road_type_order": ",".join(mtunet.ROAD_TYPES),
        "vpd.detections": (
            "raw [N,18,15,15]: channel 6*a+k for anchor a, k = tx,ty,tw,th,objectness,class; at row i, column j: "
            "cx = (j + sigmoid(tx)) * cell_px, cy = (i + sigmoid(ty)) * cell_px, w = anchor_w[a] * exp(tw), "
            "h = anchor_h[a] * exp(th), score = sigmoid(objectness) * sigmoid(class); pixels of the 228x228 input"
        ),
        "vpd.grid": str(mtunet.GRID),
        "vpd.cell_px": f"{mtunet.INPUT_SIZE / mtunet.GRID:.10g}",
        "vpd.anchors_px": json.dumps(anchors),
        "vpd.classes": "car",
        "vpd.pose_grid": str(cfg.pose_grid),
        "vpd.params": str(mtunet.count_params(net)),
        "vpd.macs": str(mtunet.count_macs(net)),
    }
    props.update(extra or {})
    return props


def export(net: mtunet.MTUNet, out_path: str, extra_meta: dict | None = None, check: bool = True) -> dict:
    """Write `out_path` atomically; returns the check report (max abs difference per output)."""
    net = net.eval()
    model = mtunet.ContractModel(net).eval()
    dummy = torch.rand(1, 3, mtunet.INPUT_SIZE, mtunet.INPUT_SIZE, generator=torch.Generator().manual_seed(1))
    out_dir = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(out_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".export-", suffix=".onnx", dir=out_dir)
    os.close(fd)
    try:
        # The TorchScript exporter (torch >= 2.9 defaults to the dynamo one, which needs onnxscript
        # and writes another graph); 1.13 has no such argument.
        legacy = {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}
        with torch.no_grad():
            torch.onnx.export(
                model,
                dummy,
                tmp,
                input_names=["image"],
                output_names=list(mtunet.OUTPUT_NAMES),
                dynamic_axes={n: {0: "N"} for n in ("image",) + mtunet.OUTPUT_NAMES},
                opset_version=OPSET,
                do_constant_folding=True,
                **legacy,
            )
        with open(tmp, "ab") as f:
            f.write(metadata_bytes(contract_metadata(net, extra_meta)))
        report = check_onnx(net, tmp) if check else {}
        os.chmod(tmp, 0o644)
        os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return report


def check_onnx(net: mtunet.MTUNet, path: str, batch: int = 2, tol: float = 1e-4) -> dict:
    """Run onnxruntime and PyTorch on the same random batch; raise if any output differs by more than
    tol times its largest magnitude (at least 1)."""
    from quantize import session

    sess = session(path, 1)
    x = torch.rand(batch, 3, mtunet.INPUT_SIZE, mtunet.INPUT_SIZE, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = mtunet.ContractModel(net.eval())(x)
    got = sess.run(list(mtunet.OUTPUT_NAMES), {"image": x.numpy()})
    expect_shapes = {
        "lane_logits": (batch, 1, 228, 228),
        "heading": (batch, 1),
        "road_type": (batch, 3),
        "detections": (batch, 18, 15, 15),
    }
    report = {}
    for name, r, g in zip(mtunet.OUTPUT_NAMES, ref, got):
        if tuple(g.shape) != expect_shapes[name]:
            raise AssertionError(f"{path}: output {name} has shape {g.shape}, expected {expect_shapes[name]}")
        r = r.numpy()
        d = float(np.max(np.abs(r - g)))
        report[name] = d
        # Relative to the output's size past 1: float32 sums of different order differ in
        # proportion (raw detection logits reach hundreds on random inputs).
        scale = max(1.0, float(np.max(np.abs(r))))
        if not d <= tol * scale:
            raise AssertionError(
                f"{path}: output {name} differs from PyTorch by {d:.3g} > {tol} x {scale:.3g} (its largest magnitude)")
    meta = sess.get_modelmeta().custom_metadata_map
    if json.loads(meta["vpd.anchors_px"]) is None:
        raise AssertionError("anchors missing from metadata")
    return report


def load_checkpoint(path: str) -> tuple[mtunet.MTUNet, dict]:
    ck = torch.load(path, map_location="cpu", weights_only=False)  # our own checkpoints (config dict)
    cfg = mtunet.MTUNetConfig.from_dict(ck["config"])
    net = mtunet.MTUNet(cfg)
    net.load_state_dict(ck["state_dict"])
    return net.eval(), ck


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="model.pt written by training/train.py")
    p.add_argument("--untrained", action="store_true", help="export a freshly initialised, seeded model")
    p.add_argument("--backbone", default="unet1x", choices=["unet2x", "unet1x", "mresunet"])
    p.add_argument("--width", type=float, default=0.125)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.checkpoint:
        net, ck = load_checkpoint(a.checkpoint)
        extra = {"vpd.trained": "true", "vpd.training": json.dumps(ck.get("summary", {}))}
    elif a.untrained:
        net = mtunet.build(a.backbone, a.width, seed=a.seed)
        extra = {"vpd.trained": "false", "vpd.seed": str(a.seed)}
    else:
        p.error("give --checkpoint or --untrained")
    report = export(net, a.out, extra)
    print(json.dumps({"out": a.out, "sha256": sha256(a.out), "max_abs_diff": report}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
