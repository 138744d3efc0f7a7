"""Evaluate an MTUNet ONNX model on the held-out (test) tracks of a `vpd dataset export` folder:
the paper's Table V (detection recall and AP at IoU 0.5, lane recall and F1, heading MAE in rad,
road-type accuracy) and Table VI (parameters, MACs, FPS).

    python training/evaluate.py --model models/mtunet-compact.onnx --data DIR [--split test] [--json OUT]

Everything is computed from the ONNX outputs with numpy, decoded exactly as training/README.md says
(the same decoding the Rust side implements), so the numbers are those of the shipped file.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dataset import VpdDataset  # noqa: E402

PAPER_TORCS_MTUNET_1X = {
    "det_recall": 0.956, "det_ap50_pct": 59.25, "lane_recall": 0.901, "lane_f1": 0.882,
    "heading_mae_rad": 0.004, "road_type_acc_pct": 94.30,
    "params_M": 25.50, "macs_G": 13.69, "fps": 40.77,
}
DET_CONF = 0.25  # darknet's conf_thresh for the reported recall
NMS_IOU = 0.45
LANE_THRESHOLD_LOGIT = 0.0


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def decode_detections(det: np.ndarray, anchors: np.ndarray, cell: float, conf: float = 0.001, top_k: int = 20):
    """One image's raw [18,15,15] -> list of (score, x1, y1, x2, y2) after NMS."""
    g = det.shape[-1]
    p = det.reshape(len(anchors), 6, g, g)
    gy, gx = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
    cx = (gx[None] + sigmoid(p[:, 0])) * cell
    cy = (gy[None] + sigmoid(p[:, 1])) * cell
    w = anchors[:, 0, None, None] * np.exp(np.minimum(p[:, 2], 10))
    h = anchors[:, 1, None, None] * np.exp(np.minimum(p[:, 3], 10))
    score = sigmoid(p[:, 4]) * sigmoid(p[:, 5])
    keep = score.reshape(-1) >= conf
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1).reshape(-1, 4)[keep]
    scores = score.reshape(-1)[keep]
    order = np.argsort(-scores)
    out = []
    for k in order:
        if len(out) >= top_k:
            break
        b = boxes[k]
        if all(iou_xyxy(b, o[1:]) <= NMS_IOU for o in out):
            out.append((float(scores[k]), *map(float, b)))
    return out


def iou_xyxy(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def average_precision(dets: list, n_gt: int) -> float:
    """VOC all-point interpolated AP; dets = [(score, is_tp)]."""
    if n_gt == 0:
        return float("nan")
    dets = sorted(dets, key=lambda d: -d[0])
    tp = np.cumsum([d[1] for d in dets]) if dets else np.zeros(0)
    fp = np.cumsum([not d[1] for d in dets]) if dets else np.zeros(0)
    rec = np.concatenate([[0.0], tp / n_gt, [tp[-1] / n_gt if len(tp) else 0.0]])
    prec = np.concatenate([[1.0], tp / np.maximum(tp + fp, 1), [0.0]])
    for i in range(len(prec) - 2, -1, -1):
        prec[i] = max(prec[i], prec[i + 1])
    return float(np.sum((rec[1:] - rec[:-1]) * prec[1:]))


def _dilate(m: np.ndarray, r: int) -> np.ndarray:
    out = m.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(m, dy, 0), dx, 1)
    return out


class Metrics:
    def __init__(self):
        self.det = []  # (score, tp)
        self.n_gt = 0
        self.det_tp_conf = 0
        self.lane = np.zeros(3, np.int64)  # tp, fp, fn
        self.lane_tol = np.zeros(3, np.int64)
        self.heading_err = []
        self.road_ok = 0
        self.road_n = 0

    def add(self, outputs: dict, sample, anchors: np.ndarray, cell: float):
        # Detection: greedy matching by score at IoU 0.5.
        gts = [(x, y, x + w, y + h) for x, y, w, h in sample.boxes.tolist()]
        self.n_gt += len(gts)
        used = [False] * len(gts)
        for score, *b in decode_detections(outputs["detections"], anchors, cell):
            best, bi = 0.0, -1
            for k, g in enumerate(gts):
                if not used[k]:
                    v = iou_xyxy(b, g)
                    if v > best:
                        best, bi = v, k
            tp = best >= 0.5
            if tp:
                used[bi] = True
                if score >= DET_CONF:
                    self.det_tp_conf += 1
            self.det.append((score, tp))
        # Lanes: pixel-level at logit > 0; also with a 1-pixel tolerance either way.
        pred = outputs["lane_logits"][0] > LANE_THRESHOLD_LOGIT
        gt = sample.mask > 0
        self.lane += [np.sum(pred & gt), np.sum(pred & ~gt), np.sum(~pred & gt)]
        gt_d, pred_d = _dilate(gt, 1), _dilate(pred, 1)
        self.lane_tol += [np.sum(gt & pred_d), np.sum(pred & ~gt_d), np.sum(gt & ~pred_d)]
        # Pose.
        h = float(np.clip(outputs["heading"][0], 1e-6, 1 - 1e-6))
        self.heading_err.append(abs(self.heading_scale * np.log(h / (1 - h)) - sample.heading_rad))
        if sample.road_type >= 0:
            self.road_n += 1
            self.road_ok += int(np.argmax(outputs["road_type"]) == sample.road_type)

    def table_v(self) -> dict:
        tp, fp, fn = (int(v) for v in self.lane)
        rec = tp / max(tp + fn, 1)
        prec = tp / max(tp + fp, 1)
        ttp_r, tfp, tfn = (int(v) for v in self.lane_tol)
        t_rec = ttp_r / max(ttp_r + tfn, 1)
        # Tolerant precision: predicted pixels within 1 px of a line count as right.
        t_prec = 1 - tfp / max(int(self.lane[0] + self.lane[1]), 1)
        return {
            "det_recall": self.det_tp_conf / self.n_gt if self.n_gt else float("nan"),
            "det_ap50_pct": 100 * average_precision(self.det, self.n_gt),
            "det_gt_boxes": self.n_gt,
            "lane_recall": rec,
            "lane_precision": prec,
            "lane_f1": 2 * prec * rec / max(prec + rec, 1e-12),
            "lane_recall_tol1px": t_rec,
            "lane_f1_tol1px": 2 * t_prec * t_rec / max(t_prec + t_rec, 1e-12),
            "heading_mae_rad": float(np.mean(self.heading_err)) if self.heading_err else float("nan"),
            "road_type_acc_pct": 100 * self.road_ok / self.road_n if self.road_n else float("nan"),
        }


def load_session(path: str, threads: int = 1):
    # vpd infer's session options (spinning off: a busy second core makes spinning threads
    # several times slower), in their one home.
    from quantize import session

    return session(path, threads)


def evaluate(model_path: str, data: str, split: str = "test", limit: int | None = None, batch: int = 8,
             fps_frames: int = 50, threads: int = 1, progress=None) -> dict:
    sess = load_session(model_path, threads)
    meta = sess.get_modelmeta().custom_metadata_map
    anchors = np.asarray(json.loads(meta["vpd.anchors_px"]), dtype=np.float32)
    cell = float(meta["vpd.cell_px"])
    ds = VpdDataset(data, split, limit=limit)
    if len(ds) == 0:
        raise SystemExit(f"{data}: split {split!r} has no frames")
    m = Metrics()
    m.heading_scale = float(meta["vpd.heading_scale_rad"])
    names = [o.name for o in sess.get_outputs()]
    for start in range(0, len(ds), batch):
        samples = [ds.get(i) for i in range(start, min(start + batch, len(ds)))]
        x = np.stack([s.image for s in samples]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        outs = dict(zip(names, sess.run(names, {"image": x})))
        for k, s in enumerate(samples):
            m.add({n: v[k] for n, v in outs.items()}, s, anchors, cell)
        if progress:
            progress(min(start + batch, len(ds)), len(ds))
    table_v = m.table_v()
    table_v["frames"] = len(ds)
    table_v["tracks"] = ds.tracks
    return {"table_v": table_v, "table_vi": table_vi(model_path, meta, fps_frames, threads)}


def table_vi(model_path: str, meta: dict, frames: int = 50, threads: int = 1) -> dict:
    """Parameters and MACs (counted in PyTorch at export, stored in the metadata) and FPS of the ONNX
    model with onnxruntime on this CPU, batch 1, `threads` intra-op threads."""
    out = {"params_M": float(meta.get("vpd.params", "nan")) / 1e6, "macs_G": float(meta.get("vpd.macs", "nan")) / 1e9}
    if frames > 0:
        sess = load_session(model_path, threads)
        x = np.random.default_rng(0).random((1, 3, 228, 228), dtype=np.float32)
        for _ in range(3):
            sess.run(None, {"image": x})
        t0 = time.perf_counter()
        for _ in range(frames):
            sess.run(None, {"image": x})
        out["fps"] = frames / (time.perf_counter() - t0)
        out["fps_setup"] = f"onnxruntime CPU, batch 1, {threads} thread(s), {platform.processor() or platform.machine()}"
    return out


def format_tables(r: dict) -> str:
    v, vi, p = r["table_v"], r["table_vi"], PAPER_TORCS_MTUNET_1X
    rows = [
        ("Det recall", f"{v['det_recall']:.3f}", f"{p['det_recall']:.3f}"),
        ("Det AP50 (%)", f"{v['det_ap50_pct']:.2f}", f"{p['det_ap50_pct']:.2f}"),
        ("Lane recall", f"{v['lane_recall']:.3f}", f"{p['lane_recall']:.3f}"),
        ("Lane F1", f"{v['lane_f1']:.3f}", f"{p['lane_f1']:.3f}"),
        ("Heading MAE (rad)", f"{v['heading_mae_rad']:.4f}", f"{p['heading_mae_rad']:.3f}"),
        ("Road type acc (%)", f"{v['road_type_acc_pct']:.2f}", f"{p['road_type_acc_pct']:.2f}"),
        ("Params (M)", f"{vi['params_M']:.3f}", f"{p['params_M']:.2f}"),
        ("MACs (G)", f"{vi['macs_G']:.3f}", f"{p['macs_G']:.2f}"),
        ("FPS", f"{vi.get('fps', float('nan')):.1f}", f"{p['fps']:.2f} (RTX 2080 Ti)"),
    ]
    w = max(len(r_[0]) for r_ in rows)
    lines = [f"Table V / VI on {v['frames']} frames of {', '.join(v['tracks'])}",
             f"{'metric':<{w}}  {'this model':>12}  paper MTUNet_1x TORCS Det+Seg+Pose"]
    lines += [f"{a:<{w}}  {b:>12}  {c}" for a, b, c in rows]
    lines.append(f"(lane with 1-px tolerance: recall {v['lane_recall_tol1px']:.3f}, F1 {v['lane_f1_tol1px']:.3f}; "
                 f"lane precision {v['lane_precision']:.3f}; {v['det_gt_boxes']} ground-truth boxes; "
                 f"FPS: {vi.get('fps_setup', '-')})")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="ONNX file")
    p.add_argument("--data", required=True, help="folder written by `vpd dataset export`")
    p.add_argument("--split", default="test", choices=["test", "train", "all"])
    p.add_argument("--limit", type=int, help="first N frames only")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--fps-frames", type=int, default=50)
    p.add_argument("--json", help="also write the results here")
    a = p.parse_args(argv)
    r = evaluate(a.model, a.data, a.split, a.limit, fps_frames=a.fps_frames, threads=a.threads)
    print(format_tables(r))
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump(r, f, indent=1)
        os.replace(a.json + ".tmp", a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
