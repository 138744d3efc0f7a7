"""Static int8 quantization of a model with the ONNX contract (training/README.md, "Model contract"),
calibrated on training frames of a `vpd dataset export` folder.

    python training/quantize.py --model models/mtunet-compact.onnx --data DIR \\
        --out models/mtunet-compact.int8.onnx [--frames 64] [--format qdq|qoperator] [--force]

ONNX Runtime's `quantize_static`: weights int8 per output channel (symmetric), activations uint8
per tensor (asymmetric, MinMax ranges over the calibration frames), after ORT's pre-processing
(symbolic shape inference, constant folding). Calibration frames: `--frames` training-split frames
of DIR, evenly spaced over the split (test tracks are never used). The output keeps the input's
name, the four output names and the dynamic batch; every metadata_props entry of the fp32 model is
carried over, and `vpd.precision` = "int8", `vpd.fp32_sha256` (the input file's sha256) and
`vpd.quantization` (JSON: format, types, calibration frames, layers kept in fp32, the check below)
are added. Written beside the output and renamed when complete; the input is never overwritten.

What stays fp32, by default: layers with fewer than 16 output channels (`--fp32-channels`; ORT's int8
convolutions lose to its fp32 ones there: the compact model's full-resolution layers of 4-8
channels, and the 1-6-channel heads) and Gemm layers (`--fp32-ops`; the pose subnet's small fully
connected layers, no measurable cost). QOperator by default: on the compact model it ran about
1.13x faster than QDQ with the same accuracy (training/README.md, "Int8"). `--keep-fp32 OUTPUT[:K]`
(repeatable) leaves the last K (default 1) weighted layers (Conv, Gemm,
MatMul, ConvTranspose) on every path into that output, and what follows them, in fp32;
`--exclude-nodes REGEX` excludes nodes by name. After writing, a check (`--check-frames`, 0 = none)
runs fp32 and int8 on test-split frames of DIR (else training frames not used for calibration) and
prints lane-mask IoU (logit > 0), heading and road-type agreement, detection-score differences
and single-thread latency of both.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import re
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

OUTPUTS = ("lane_logits", "heading", "road_type", "detections")
WEIGHTED = {"Conv", "ConvTranspose", "Gemm", "MatMul"}
FORMATS = ("qdq", "qoperator")
DEFAULT_FORMAT = "qoperator"
DEFAULT_FP32_CHANNELS = 16
DEFAULT_FP32_OPS = "Gemm"


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(data: str) -> list[dict]:
    path = os.path.join(data, "manifest.json")
    try:
        with open(path) as f:
            m = json.load(f)
    except FileNotFoundError:
        raise SystemExit(f"{path}: not found: --data expects a folder written by `vpd dataset export`") from None
    if m.get("format") != "vpd-dataset":
        raise SystemExit(f"{path}: format {m.get('format')!r}, expected 'vpd-dataset'")
    return m["frames"]


def evenly(frames: list, n: int) -> list:
    if n >= len(frames):
        return list(frames)
    idx = np.unique(np.linspace(0, len(frames) - 1, n).round().astype(int))
    return [frames[i] for i in idx]


def load_image(data: str, frame: dict) -> np.ndarray:
    """[3,228,228] float32 RGB in [0,1], as `vpd infer` feeds the model."""
    from PIL import Image

    img = np.asarray(Image.open(os.path.join(data, frame["image"])).convert("RGB"), dtype=np.float32) / 255.0
    if img.shape != (228, 228, 3):
        raise SystemExit(f"{data}: frame {frame['id']} is {img.shape[1]}x{img.shape[0]}, the contract needs 228x228")
    return np.ascontiguousarray(img.transpose(2, 0, 1))


def out_channels(model, node) -> int | None:
    """Output channels (features) of a weighted node, from its weight initializer."""
    init = {t.name: t for t in model.graph.initializer}
    if node.op_type not in WEIGHTED or len(node.input) < 2 or node.input[1] not in init:
        return None
    dims = list(init[node.input[1]].dims)
    attrs = {a.name: a for a in node.attribute}
    if node.op_type == "Conv":
        return dims[0]
    if node.op_type == "ConvTranspose":
        return dims[1] * (attrs["group"].i if "group" in attrs else 1)
    if node.op_type == "Gemm":
        return dims[0] if "transB" in attrs and attrs["transB"].i else dims[-1]
    return dims[-1]


def narrow_layers(model, min_channels: int) -> list[str]:
    """Weighted nodes with fewer than `min_channels` output channels."""
    out = []
    for n in model.graph.node:
        c = out_channels(model, n)
        if c is not None and c < min_channels:
            out.append(n.name)
    return out


def fp32_tail(model, output: str, depth: int) -> list[str]:
    """Names of the nodes on every path into `output` back to, and including, the `depth`-th
    weighted node (Conv, Gemm, MatMul, ConvTranspose) met on that path."""
    producer = {o: n for n in model.graph.node for o in n.output}
    if output not in {o.name for o in model.graph.output}:
        raise SystemExit(f"--keep-fp32 {output}: no such output (outputs: {[o.name for o in model.graph.output]})")
    keep, stack = set(), [(output, depth)]
    while stack:
        tensor, left = stack.pop()
        node = producer.get(tensor)
        if node is None or left <= 0:
            continue
        if node.op_type == "Constant":
            continue
        keep.add(node.name)
        left_after = left - 1 if node.op_type in WEIGHTED else left
        if left_after > 0:
            stack.extend((i, left_after) for i in node.input if i)
    return sorted(keep)


def upconvs_as_conv(model, min_channels: int = 0) -> list[str]:
    """Rewrites each ConvTranspose whose kernel equals its stride (the UNet's 2x2 stride-2
    up-convolutions) as the same map in two steps: a 1x1 Conv to k*k times the channels, then
    DepthToSpace (CRD) spreading each k*k group over its k x k output pixels. Exact (the same
    products and sums), and it lets the quantizer run the up-convolutions as int8 QLinearConv:
    ORT's CPU provider has no int8 ConvTranspose, so they otherwise stay fp32 (8 % of
    MTUNet_1x's int8 time). Those with fewer than `min_channels` output channels are left as they
    are, to stay fp32 with the other narrow layers. Returns the names of the nodes rewritten."""
    from onnx import helper, numpy_helper

    init = {t.name: t for t in model.graph.initializer}
    done, nodes = [], []
    for n in model.graph.node:
        a = {x.name: helper.get_attribute_value(x) for x in n.attribute}
        k = list(a.get("kernel_shape", []))
        ok = (n.op_type == "ConvTranspose" and len(n.input) >= 2 and n.input[1] in init and len(k) == 2
              and k[0] == k[1] and list(a.get("strides", [1, 1])) == k and a.get("group", 1) == 1
              and not any(a.get("pads", [])) and not any(a.get("output_padding", []))
              and all(d == 1 for d in a.get("dilations", [1, 1])) and "output_shape" not in a
              and a.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET"))
        if not ok:
            nodes.append(n)
            continue
        w = numpy_helper.to_array(init[n.input[1]])  # [Cin, Cout, k, k]
        cin, cout, b = w.shape[0], w.shape[1], k[0]
        if cout < min_channels:
            nodes.append(n)
            continue
        # Output channel co*k*k + i*k + j of the 1x1 conv is pixel (i, j) of channel co (CRD order).
        w2 = np.ascontiguousarray(w.transpose(1, 2, 3, 0).reshape(cout * b * b, cin, 1, 1))
        name = n.name or n.output[0]
        wn, mid = f"{name}/as_conv/weight", f"{n.output[0]}/as_conv"
        model.graph.initializer.append(numpy_helper.from_array(w2, wn))
        ins = [n.input[0], wn]
        if len(n.input) > 2 and n.input[2]:
            bias = numpy_helper.to_array(init[n.input[2]])
            model.graph.initializer.append(numpy_helper.from_array(np.repeat(bias, b * b), f"{name}/as_conv/bias"))
            ins.append(f"{name}/as_conv/bias")
        nodes.append(helper.make_node("Conv", ins, [mid], name=f"{name}/as_conv", kernel_shape=[1, 1]))
        nodes.append(helper.make_node("DepthToSpace", [mid], list(n.output), name=f"{name}/as_conv/d2s",
                                      blocksize=b, mode="CRD"))
        done.append(name)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    # Initializers that only the rewritten nodes read are dropped.
    used = {i for n in model.graph.node for i in n.input}
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return done


def session(path_or_bytes, threads: int = 1, profile_prefix: str | None = None):
    """An onnxruntime CPU session as `vpd infer` opens one (spinning off); with `profile_prefix`,
    ORT's profiler writes its trace there (training/profile_ops.py)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(path_or_bytes, so, providers=["CPUExecutionProvider"])


def heading_rad(h: np.ndarray, scale: float) -> np.ndarray:
    h = np.clip(h.astype(np.float64), 1e-7, 1 - 1e-7)
    return scale * np.log(h / (1 - h))


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def compare(fp32_path: str, int8_path: str, images: np.ndarray, scale: float, reps: int = 1) -> dict:
    """int8 against fp32 on the same frames: agreement of the decoded outputs, and latency
    (batch 1, one thread, median over frames, interleaved so both see the same machine load)."""
    s32, s8 = session(fp32_path), session(int8_path)
    outs32, outs8 = {k: [] for k in OUTPUTS}, {k: [] for k in OUTPUTS}
    t32, t8 = [], []
    for _ in range(reps):
        for x in images:
            x = x[None]
            for s, outs, ts in ((s32, outs32, t32), (s8, outs8, t8)):
                t = time.perf_counter()
                r = s.run(list(OUTPUTS), {"image": x})
                ts.append(time.perf_counter() - t)
                if len(outs["heading"]) < len(images):
                    for k, v in zip(OUTPUTS, r):
                        outs[k].append(v[0])
    a = {k: np.stack(v) for k, v in outs32.items()}
    b = {k: np.stack(v) for k, v in outs8.items()}
    la, lb = a["lane_logits"] > 0, b["lane_logits"] > 0
    inter = np.logical_and(la, lb).sum(axis=(1, 2, 3))
    union = np.logical_or(la, lb).sum(axis=(1, 2, 3))
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    dh = np.abs(heading_rad(a["heading"][:, 0], scale) - heading_rad(b["heading"][:, 0], scale))
    det_a = sigmoid(a["detections"][:, 4::6]) * sigmoid(a["detections"][:, 5::6])
    det_b = sigmoid(b["detections"][:, 4::6]) * sigmoid(b["detections"][:, 5::6])
    ms32, ms8 = 1e3 * float(np.median(t32)), 1e3 * float(np.median(t8))
    return {
        "frames": int(len(images)),
        "lane_iou_mean": float(iou.mean()),
        "lane_iou_min": float(iou.min()),
        "lane_pixels_fp32": float(la.sum(axis=(1, 2, 3)).mean()),
        "lane_pixels_int8": float(lb.sum(axis=(1, 2, 3)).mean()),
        "heading_diff_mean_rad": float(dh.mean()),
        "heading_diff_max_rad": float(dh.max()),
        "road_type_argmax_agree": float(np.mean(a["road_type"].argmax(1) == b["road_type"].argmax(1))),
        "road_type_prob_diff_max": float(np.abs(a["road_type"] - b["road_type"]).max()),
        "det_score_diff_max": float(np.abs(det_a - det_b).max()),
        "det_score_diff_mean": float(np.abs(det_a - det_b).mean()),
        "ms_fp32": ms32,
        "ms_int8": ms8,
        "speedup": ms32 / ms8,
    }


class Frames:
    """onnxruntime.quantization.CalibrationDataReader over preloaded frames, one per call."""

    def __init__(self, images: np.ndarray):
        self.images = images
        self.i = 0

    def get_next(self):
        if self.i >= len(self.images):
            return None
        self.i += 1
        return {"image": self.images[self.i - 1][None]}

    def rewind(self):
        self.i = 0


class _ShapeArithmetic(logging.Filter):
    """Drops the quantizer's warning about the int64 tensors of shape arithmetic (Shape, Gather,
    Slice of the UNet's skip crops): they are not meant to be quantized."""

    def filter(self, record):
        msg = record.getMessage()
        return not ("unsupported type to quantize" in msg and "elem_type: 7\n" in msg)


def quantize(fp32_path: str, out_tmp: str, images: np.ndarray, fmt: str, exclude: list[str], keep: list[tuple[str, int]],
             workdir: str, calibrate: str = "minmax", fp32_channels: int = 0, fp32_ops: tuple = (),
             upconvs: bool = True) -> list[str]:
    """Writes the int8 model to `out_tmp` (no metadata yet); returns the nodes kept in fp32."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src = fp32_path
    if upconvs:
        m = onnx.load(fp32_path)
        if upconvs_as_conv(m, fp32_channels):
            src = os.path.join(workdir, "upconvs.onnx")
            onnx.save(m, src)
    pre = os.path.join(workdir, "pre.onnx")
    try:
        quant_pre_process(src, pre)
    except Exception as e:  # symbolic shape inference gives up on some graphs: ONNX's alone then
        print(f"quantize: pre-processing with symbolic shapes failed ({e}); without", file=sys.stderr)
        quant_pre_process(src, pre, skip_symbolic_shape=True)
    m = onnx.load(pre)
    excluded = set(narrow_layers(m, fp32_channels))
    excluded.update(n.name for n in m.graph.node if n.op_type in fp32_ops)
    for out, depth in keep:
        excluded.update(fp32_tail(m, out, depth))
    for pattern in exclude:
        rx = re.compile(pattern)
        hit = [n.name for n in m.graph.node if rx.search(n.name)]
        if not hit:
            raise SystemExit(f"--exclude-nodes {pattern!r}: matches no node")
        excluded.update(hit)
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[calibrate]
    quiet = _ShapeArithmetic()
    logging.getLogger().addFilter(quiet)
    try:
        _quantize_static(pre, out_tmp, images, fmt, excluded, method)
    finally:
        logging.getLogger().removeFilter(quiet)
    return sorted(excluded)


def _quantize_static(pre, out_tmp, images, fmt, excluded, method):
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    quantize_static(
        pre,
        out_tmp,
        Frames(images),
        quant_format=QuantFormat.QDQ if fmt == "qdq" else QuantFormat.QOperator,
        per_channel=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=sorted(excluded),
        calibrate_method=method,
        extra_options={"WeightSymmetric": True, "ActivationSymmetric": False},
    )


def check_contract(path: str) -> None:
    """The written model has the contract's input and outputs, and a dynamic batch (runs at N = 2)."""
    s = session(path)
    ins = s.get_inputs()
    if [i.name for i in ins] != ["image"] or ins[0].type != "tensor(float)":
        raise SystemExit(f"{path}: input is {[(i.name, i.type) for i in ins]}, expected image float32")
    names = [o.name for o in s.get_outputs()]
    if sorted(names) != sorted(OUTPUTS):
        raise SystemExit(f"{path}: outputs {names}, expected {list(OUTPUTS)}")
    r = s.run(list(OUTPUTS), {"image": np.random.default_rng(0).random((2, 3, 228, 228), dtype=np.float32)})
    want = {"lane_logits": (2, 1, 228, 228), "heading": (2, 1), "road_type": (2, 3), "detections": (2, 18, 15, 15)}
    for k, v in zip(OUTPUTS, r):
        if v.shape != want[k] or v.dtype != np.float32:
            raise SystemExit(f"{path}: output {k} is {v.dtype} {v.shape} at batch 2, expected float32 {want[k]}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="fp32 ONNX model with the contract")
    p.add_argument("--data", required=True, help="folder written by `vpd dataset export` (training frames calibrate)")
    p.add_argument("--out", required=True, help="int8 ONNX file to write (e.g. models/NAME.int8.onnx)")
    p.add_argument("--frames", type=int, default=64, help="calibration frames, evenly spaced over the training split")
    p.add_argument("--format", choices=FORMATS, default=DEFAULT_FORMAT,
                   help=f"QOperator (QLinearConv etc.) or QDQ (Quantize/DequantizeLinear pairs) [default: {DEFAULT_FORMAT}]")
    p.add_argument("--calibrate", choices=["minmax", "entropy", "percentile"], default="minmax")
    p.add_argument("--fp32-channels", type=int, default=DEFAULT_FP32_CHANNELS, metavar="C",
                   help="keep weighted layers with fewer than C output channels in fp32 (0: quantize all) "
                        f"[default: {DEFAULT_FP32_CHANNELS}]")
    p.add_argument("--fp32-ops", default=DEFAULT_FP32_OPS, metavar="OP,OP",
                   help=f"operator types kept in fp32 ('' for none) [default: {DEFAULT_FP32_OPS}]")
    p.add_argument("--upconvs", choices=["conv", "keep"], default="conv",
                   help="conv: rewrite each kernel-equals-stride ConvTranspose as a 1x1 Conv + DepthToSpace "
                        "(exact) so that it runs in int8; keep: leave it, and fp32 [default: conv]")
    p.add_argument("--keep-fp32", action="append", default=[], metavar="OUTPUT[:K]",
                   help="keep the last K weighted layers into this output in fp32 (repeatable)")
    p.add_argument("--exclude-nodes", action="append", default=[], metavar="REGEX", help="keep matching nodes in fp32")
    p.add_argument("--check-frames", type=int, default=32, help="test-split frames for the fp32 vs int8 check (0: none)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    a = p.parse_args(argv)

    import onnx

    src, out = os.path.abspath(a.model), os.path.abspath(a.out)
    if not os.path.isfile(src):
        print(f"quantize: --model {a.model}: not found", file=sys.stderr)
        return 2
    if os.path.exists(out) and (os.path.samefile(src, out) or os.path.abspath(a.data) == out):
        print(f"quantize: --out {a.out} is an input; refusing to overwrite it", file=sys.stderr)
        return 2
    if os.path.exists(out) and not a.force:
        print(f"quantize: {a.out} exists (give --force to replace it)", file=sys.stderr)
        return 2
    if a.frames < 1:
        p.error("--frames: at least 1")
    keep = []
    for k in a.keep_fp32:
        name, _, depth = k.partition(":")
        keep.append((name, int(depth) if depth else 1))

    fp32 = onnx.load(src)
    meta = {e.key: e.value for e in fp32.metadata_props}
    if meta.get("vpd.precision", "fp32") != "fp32":
        print(f"quantize: {a.model} is already {meta['vpd.precision']}", file=sys.stderr)
        return 2
    scale = float(meta.get("vpd.heading_scale_rad", 0.1))
    frames = read_manifest(a.data)
    train = [f for f in frames if f["split"] == "train"]
    if not train:
        raise SystemExit(f"{a.data}: no training frames to calibrate on")
    calib = evenly(train, a.frames)
    images = np.stack([load_image(a.data, f) for f in calib])
    test = [f for f in frames if f["split"] == "test"]
    used = {f["id"] for f in calib}
    held = test if test else [f for f in train if f["id"] not in used]
    check = evenly(held, a.check_frames) if a.check_frames > 0 else []

    out_dir = os.path.dirname(out)
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="vpd-quantize-") as work:
        q = os.path.join(work, "q.onnx")
        kept = quantize(src, q, images, a.format, a.exclude_nodes, keep, work, a.calibrate, a.fp32_channels,
                        tuple(o for o in a.fp32_ops.split(",") if o), a.upconvs == "conv")
        model = onnx.load(q)
        report = None
        if check:
            report = compare(src, q, np.stack([load_image(a.data, f) for f in check]), scale)
        info = {
            "tool": "training/quantize.py (onnxruntime.quantization.quantize_static)",
            "onnxruntime": __import__("onnxruntime").__version__,
            "format": a.format,
            "weights": "int8, per channel, symmetric",
            "activations": "uint8, per tensor, asymmetric",
            "calibration": {"method": a.calibrate, "frames": len(calib), "split": "train",
                            "data": os.path.basename(os.path.normpath(a.data)),
                            "frame_ids": [f["id"] for f in calib][:8] + (["..."] if len(calib) > 8 else [])},
            "fp32_channels": a.fp32_channels,
            "fp32_ops": a.fp32_ops,
            "fp32_nodes": kept,
            "upconvs": a.upconvs,
            # The agreement only (deterministic), so the same command writes the same bytes.
            "check": report and {"split": "test" if test else "train (not calibration)",
                                 **{k: v for k, v in report.items() if not k.startswith("ms_") and k != "speedup"}},
        }
        del model.metadata_props[:]
        for k, v in meta.items():
            model.metadata_props.add(key=k, value=v)
        for k, v in {"vpd.precision": "int8", "vpd.fp32_sha256": sha256(src),
                     "vpd.quantization": json.dumps(info)}.items():
            model.metadata_props.add(key=k, value=v)
        model.producer_name = "vpd training/quantize.py"
        fd, tmp = tempfile.mkstemp(prefix=".quantize-", suffix=".onnx", dir=out_dir)
        os.close(fd)
        try:
            onnx.save(model, tmp)
            check_contract(tmp)
            os.chmod(tmp, 0o644)
            os.replace(tmp, out)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    print(json.dumps({"out": a.out, "sha256": sha256(out), "fp32_sha256": sha256(src), "format": a.format,
                      "calibration_frames": len(calib), "fp32_nodes": len(kept), "seconds": round(time.time() - t0, 1),
                      "bytes": os.path.getsize(out), "check": report}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
