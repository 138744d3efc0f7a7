"""The paper's losses (section II-A): weighted BCE for lane pixels (eq. 1), L2 on sigmoid values and
cross-entropy for pose (eq. 2), objectness + class + CIoU for detection (eq. 3)."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

import mtunet

CELL = mtunet.INPUT_SIZE / mtunet.GRID


def lane_loss(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Eq. 1: positives weighted N-/N, negatives N+/N over the batch. Divided by the per-batch
    constant 2 N+ N- / N, which makes it the mean of the two classes' mean BCE (same gradient
    direction as the paper's sum, a scale that does not depend on the line width)."""
    pos = mask > 0.5
    n_pos = pos.sum()
    n_neg = pos.numel() - n_pos
    bce = F.binary_cross_entropy_with_logits(logits, mask, reduction="none")
    if n_pos == 0:
        return bce.mean()
    return 0.5 * (bce[pos].sum() / n_pos + bce[~pos].sum() / n_neg.clamp(min=1))


def pose_loss(heading_logit: torch.Tensor, road_logits: torch.Tensor, heading_rad: torch.Tensor,
              road: torch.Tensor, scale: float = mtunet.HEADING_SCALE_RAD):
    """Eq. 2: L_R = 1/(2B) sum |sigmoid(theta~) - sigmoid(theta)|^2 (theta in units of `scale`),
    L_C = cross-entropy over the road types (frames with an unknown road type are left out)."""
    target = mtunet.heading_to_target(heading_rad, scale)
    l_r = 0.5 * ((torch.sigmoid(heading_logit.squeeze(1)) - target) ** 2).mean()
    known = road >= 0
    l_c = F.cross_entropy(road_logits[known], road[known]) if known.any() else road_logits.sum() * 0
    return l_r, l_c


def decode_boxes(det: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Raw detections [B,18,15,15] -> [B,3,15,15,6]: cx, cy, w, h (pixels), objectness and class logits."""
    b, _, g, _ = det.shape
    p = det.view(b, mtunet.NUM_ANCHORS, 6, g, g).permute(0, 1, 3, 4, 2)
    gy, gx = torch.meshgrid(torch.arange(g, device=det.device), torch.arange(g, device=det.device), indexing="ij")
    cx = (gx + torch.sigmoid(p[..., 0])) * CELL
    cy = (gy + torch.sigmoid(p[..., 1])) * CELL
    aw = anchors[:, 0].view(1, -1, 1, 1)
    ah = anchors[:, 1].view(1, -1, 1, 1)
    w = aw * torch.exp(p[..., 2].clamp(max=4.0))
    h = ah * torch.exp(p[..., 3].clamp(max=4.0))
    return torch.stack([cx, cy, w, h, p[..., 4], p[..., 5]], dim=-1)


def box_iou_cxcywh(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU [N,M] of boxes (cx, cy, w, h)."""
    a1, a2 = a[:, None, :2] - a[:, None, 2:4] / 2, a[:, None, :2] + a[:, None, 2:4] / 2
    b1, b2 = b[None, :, :2] - b[None, :, 2:4] / 2, b[None, :, :2] + b[None, :, 2:4] / 2
    wh = (torch.min(a2, b2) - torch.max(a1, b1)).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = a[:, None, 2] * a[:, None, 3] + b[None, :, 2] * b[None, :, 3] - inter
    return inter / union.clamp(min=1e-9)


def ciou(p: torch.Tensor, g: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Complete IoU of matched boxes (cx, cy, w, h): IoU - E^2/beta^2 - alpha*gamma."""
    p1, p2 = p[:, :2] - p[:, 2:4] / 2, p[:, :2] + p[:, 2:4] / 2
    g1, g2 = g[:, :2] - g[:, 2:4] / 2, g[:, :2] + g[:, 2:4] / 2
    wh = (torch.min(p2, g2) - torch.max(p1, g1)).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    union = p[:, 2] * p[:, 3] + g[:, 2] * g[:, 3] - inter + eps
    iou = inter / union
    enc = torch.max(p2, g2) - torch.min(p1, g1)
    beta2 = (enc ** 2).sum(1) + eps
    e2 = ((p[:, :2] - g[:, :2]) ** 2).sum(1)
    gamma = (4 / math.pi ** 2) * (torch.atan(g[:, 2] / (g[:, 3] + eps)) - torch.atan(p[:, 2] / (p[:, 3] + eps))) ** 2
    with torch.no_grad():
        alpha = gamma / (1 - iou + gamma + eps)
    return iou - e2 / beta2 - alpha * gamma


def build_targets(boxes: list, anchors: torch.Tensor, g: int = mtunet.GRID, match_iou: float = 0.5):
    """Assign each ground-truth box (x, y, w, h) to the cell of its centre and to its best anchor by
    shape IoU (and to any other anchor with shape IoU > match_iou). Returns (index tensors b, a, i, j,
    and the matched boxes as cx, cy, w, h)."""
    bs, as_, is_, js, gts = [], [], [], [], []
    for bi, bx in enumerate(boxes):
        for x, y, w, h in bx.tolist():
            if w <= 1 or h <= 1:
                continue
            cx, cy = x + w / 2, y + h / 2
            j = min(max(int(cx // CELL), 0), g - 1)
            i = min(max(int(cy // CELL), 0), g - 1)
            inter = torch.minimum(anchors[:, 0], torch.tensor(w)) * torch.minimum(anchors[:, 1], torch.tensor(h))
            iou = inter / (anchors[:, 0] * anchors[:, 1] + w * h - inter)
            best = int(torch.argmax(iou))
            for a in range(anchors.shape[0]):
                if a == best or iou[a] > match_iou:
                    bs.append(bi), as_.append(a), is_.append(i), js.append(j), gts.append([cx, cy, w, h])
    t = lambda v: torch.tensor(v, dtype=torch.long)
    return t(bs), t(as_), t(is_), t(js), torch.tensor(gts, dtype=torch.float32).reshape(-1, 4)


def detection_loss(det: torch.Tensor, boxes: list, anchors: torch.Tensor, lambda_noobj: float = 1.0,
                   ignore_iou: float = 0.5, w_ciou: float = 2.0, w_obj: float = 1.0, w_cls: float = 0.5):
    """Eq. 3: L_O (BCE on objectness; positives, and negatives weighted lambda_n, leaving out those
    whose predicted box already overlaps a ground truth by > ignore_iou), L_CL (BCE on the class of
    positives), L_CI (1 - CIoU of positives). Sums over cells divided by the batch size."""
    bsz = det.shape[0]
    d = decode_boxes(det, anchors)
    b, a, i, j, gt = build_targets(boxes, anchors.detach().cpu())
    b, a, i, j, gt = b.to(det.device), a.to(det.device), i.to(det.device), j.to(det.device), gt.to(det.device)
    obj_t = torch.zeros(d.shape[:4], device=det.device)
    noobj = torch.ones_like(obj_t, dtype=torch.bool)
    with torch.no_grad():
        for bi, bx in enumerate(boxes):
            if len(bx):
                g_ = bx.to(det.device).clone()
                g_[:, :2] += g_[:, 2:] / 2
                iou = box_iou_cxcywh(d[bi, ..., :4].reshape(-1, 4), g_).max(dim=1).values
                noobj[bi] &= (iou <= ignore_iou).view(noobj.shape[1:])
    obj_t[b, a, i, j] = 1.0
    noobj[b, a, i, j] = False
    bce = F.binary_cross_entropy_with_logits(d[..., 4], obj_t, reduction="none")
    pos = obj_t > 0
    l_o = (bce[pos].sum() + lambda_noobj * bce[noobj].sum()) / bsz
    if len(b):
        pred = d[b, a, i, j]
        l_ci = (1 - ciou(pred[:, :4], gt)).sum() / bsz
        l_cl = F.binary_cross_entropy_with_logits(pred[:, 5], torch.ones_like(pred[:, 5]), reduction="sum") / bsz
    else:
        l_ci = l_cl = det.sum() * 0
    total = w_ciou * l_ci + w_obj * l_o + w_cls * l_cl
    return total, {"obj": float(l_o), "cls": float(l_cl), "ciou": float(l_ci)}
