"""Anchor boxes by k-means on the training boxes with the IoU distance d = 1 - IoU(box, centroid),
boxes and centroids aligned at one corner (only width and height count), as YOLO chose its anchors
and the paper its M = 3."""
from __future__ import annotations

import numpy as np


def wh_iou(wh: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    inter = np.minimum(wh[:, None, 0], centroids[None, :, 0]) * np.minimum(wh[:, None, 1], centroids[None, :, 1])
    union = wh[:, None, 0] * wh[:, None, 1] + centroids[None, :, 0] * centroids[None, :, 1] - inter
    return inter / np.maximum(union, 1e-9)


def kmeans_anchors(wh: np.ndarray, k: int = 3, seed: int = 0, iters: int = 300, restarts: int = 10) -> np.ndarray:
    """k anchors [k,2] (w, h in pixels) sorted by area, the best mean IoU of `restarts` seeded runs;
    raises ValueError with fewer than k boxes."""
    wh = np.asarray(wh, dtype=np.float64).reshape(-1, 2)
    wh = wh[(wh[:, 0] > 1) & (wh[:, 1] > 1)]
    if len(wh) < k:
        raise ValueError(f"k-means of {k} anchors needs at least {k} boxes wider and taller than 1 px, got {len(wh)}")
    rng = np.random.default_rng(seed)
    runs = [_kmeans_once(wh, k, rng, iters) for _ in range(restarts)]
    return max(runs, key=lambda c: mean_best_iou(wh, c))


def _kmeans_once(wh: np.ndarray, k: int, rng, iters: int) -> np.ndarray:
    # k-means++ seeding with the IoU distance.
    cents = [wh[rng.integers(len(wh))]]
    for _ in range(1, k):
        d = 1 - wh_iou(wh, np.array(cents)).max(axis=1)
        p = d**2
        cents.append(wh[rng.choice(len(wh), p=p / p.sum())] if p.sum() > 0 else wh[rng.integers(len(wh))])
    cents = np.array(cents)
    assign = None
    for _ in range(iters):
        new = np.argmax(wh_iou(wh, cents), axis=1)
        if assign is not None and np.array_equal(new, assign):
            break
        assign = new
        for j in range(k):
            if np.any(assign == j):
                cents[j] = np.median(wh[assign == j], axis=0)
    order = np.argsort(cents[:, 0] * cents[:, 1])
    return cents[order].astype(np.float32)


def mean_best_iou(wh: np.ndarray, anchors: np.ndarray) -> float:
    wh = np.asarray(wh, dtype=np.float64).reshape(-1, 2)
    return float(wh_iou(wh, np.asarray(anchors, dtype=np.float64)).max(axis=1).mean()) if len(wh) else 0.0
