"""Reader of the folders written by `vpd dataset export` (manifest.json, images/, masks/).

Frames are decoded on demand (PNG, Pillow) or cached in memory as uint8 with `cache=True`.
A horizontal flip (p = 0.5 in training) mirrors the image, mask and boxes, negates the heading and
swaps left and right road types, so the pose labels stay consistent.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
from PIL import Image

INPUT_SIZE = 228


class DatasetError(Exception):
    pass


@dataclass
class Sample:
    image: np.ndarray  # uint8 [228,228,3]
    mask: np.ndarray  # uint8 [228,228] in {0,1}
    heading_rad: float
    road_type: int  # 0 left, 1 straight, 2 right, -1 unknown
    boxes: np.ndarray  # float32 [K,4] x, y, w, h (pixels)
    track: str
    frame_id: int


class VpdDataset:
    def __init__(self, root: str, split: str, cache: bool = False, limit: int | None = None):
        self.root = root
        path = os.path.join(root, "manifest.json")
        try:
            with open(path) as f:
                m = json.load(f)
        except FileNotFoundError:
            raise DatasetError(f"{path}: not found: expected a folder written by `vpd dataset export`") from None
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: line {e.lineno}: not valid JSON: {e.msg}") from None
        if m.get("format") != "vpd-dataset":
            raise DatasetError(f"{path}: format {m.get('format')!r}, expected 'vpd-dataset'")
        if (m.get("image_width"), m.get("image_height")) != (INPUT_SIZE, INPUT_SIZE) and m.get("frames"):
            raise DatasetError(
                f"{path}: images are {m.get('image_width')}x{m.get('image_height')}, MTUNet expects "
                f"{INPUT_SIZE}x{INPUT_SIZE}: render the logs at that size"
            )
        if split not in ("train", "test", "all"):
            raise DatasetError(f"split {split!r}: expected train, test or all")
        self.manifest = m
        self.frames = [f for f in m["frames"] if split == "all" or f["split"] == split]
        if limit is not None:
            self.frames = self.frames[:limit]
        self.tracks = sorted({f["track"] for f in self.frames})
        self.cache = {} if cache else None

    def __len__(self) -> int:
        return len(self.frames)

    def all_boxes(self) -> np.ndarray:
        """Every box of the split as [K,4] (x, y, w, h), for the anchor k-means."""
        rows = [b[:4] for f in self.frames for b in f["boxes"]]
        return np.asarray(rows, dtype=np.float32).reshape(-1, 4)

    def _load(self, i: int):
        if self.cache is not None and i in self.cache:
            return self.cache[i]
        f = self.frames[i]
        try:
            img = np.asarray(Image.open(os.path.join(self.root, f["image"])).convert("RGB"), dtype=np.uint8)
            mask = np.asarray(Image.open(os.path.join(self.root, f["lane_mask"])).convert("L"), dtype=np.uint8)
        except (OSError, ValueError) as e:
            raise DatasetError(f"{self.root}: frame {f['id']}: {e}") from None
        if img.shape != (INPUT_SIZE, INPUT_SIZE, 3) or mask.shape != (INPUT_SIZE, INPUT_SIZE):
            raise DatasetError(f"{self.root}: frame {f['id']}: image {img.shape}, mask {mask.shape}, expected 228x228")
        mask = (mask > 127).astype(np.uint8)
        if self.cache is not None:
            self.cache[i] = (img, mask)
        return img, mask

    def get(self, i: int, flip: bool = False) -> Sample:
        f = self.frames[i]
        img, mask = self._load(i)
        boxes = np.asarray([b[:4] for f_ in [f] for b in f_["boxes"]], dtype=np.float32).reshape(-1, 4)
        heading = float(f["heading_rad"])
        road = int(f["road_type"])
        if flip:
            img = img[:, ::-1]
            mask = mask[:, ::-1]
            if len(boxes):
                boxes = boxes.copy()
                boxes[:, 0] = INPUT_SIZE - boxes[:, 0] - boxes[:, 2]
            heading = -heading
            road = {0: 2, 2: 0}.get(road, road)
        return Sample(np.ascontiguousarray(img), np.ascontiguousarray(mask), heading, road, boxes, f["track"], f["id"])


def collate(samples: list[Sample]):
    """Batch as torch tensors: image [B,3,H,W] in [0,1], mask [B,1,H,W], heading [B], road [B], boxes list."""
    import torch

    img = torch.from_numpy(np.stack([s.image for s in samples])).permute(0, 3, 1, 2).float().div_(255.0)
    mask = torch.from_numpy(np.stack([s.mask for s in samples])).unsqueeze(1).float()
    heading = torch.tensor([s.heading_rad for s in samples], dtype=torch.float32)
    road = torch.tensor([s.road_type for s in samples], dtype=torch.long)
    boxes = [torch.from_numpy(s.boxes) for s in samples]
    return img, mask, heading, road, boxes


def write_fake_dataset(root: str, frames_per_track: int = 4, tracks=("t-train", "t-test"), seed: int = 0) -> str:
    """A tiny dataset in the exporter's format (for tests without logs): a road-like picture with two
    lane lines, a box on some frames. Returns root."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    os.makedirs(os.path.join(root, "masks"), exist_ok=True)
    frames = []
    fid = 0
    for ti, track in enumerate(tracks):
        for k in range(frames_per_track):
            img = np.zeros((INPUT_SIZE, INPUT_SIZE, 3), np.uint8)
            img[:100] = (120, 160, 220)
            img[100:] = (70, 70, 70)
            mask = np.zeros((INPUT_SIZE, INPUT_SIZE), np.uint8)
            shift = int(rng.integers(-10, 10))
            for y in range(100, INPUT_SIZE):
                t = (y - 100) / (INPUT_SIZE - 100)
                for x0 in (114 - 8 - int(80 * t), 114 + 8 + int(80 * t)):
                    x = x0 + shift
                    if 0 <= x < INPUT_SIZE - 2:
                        img[y, x : x + 2] = 255
                        mask[y, x : x + 2] = 255
            boxes = []
            if k % 2 == 0:
                x, y, w, h = 100 + shift, 90, 24, 18
                img[y : y + h, x : x + w] = (200, 30, 30)
                boxes.append([x, y, w, h, 0])
            Image.fromarray(img).save(os.path.join(root, f"images/{fid:06}.png"))
            Image.fromarray(mask).save(os.path.join(root, f"masks/{fid:06}.png"))
            frames.append({
                "id": fid, "split": "test" if ti == len(tracks) - 1 else "train", "log": ti, "log_time": k,
                "track": track, "image": f"images/{fid:06}.png", "lane_mask": f"masks/{fid:06}.png",
                "s_m": float(k), "heading_rad": 0.02 * (k - 1), "offset_m": 0.0, "curvature_0": 0.0,
                "curvature_10": 0.0, "road_type": k % 3, "lead_present": bool(boxes),
                "lead_distance_m": 20.0, "boxes": boxes,
            })
            fid += 1
    manifest = {
        "format": "vpd-dataset", "version": 1, "image_width": INPUT_SIZE, "image_height": INPUT_SIZE,
        "road_types": ["left", "straight", "right"], "classes": {"0": "car"}, "every": 1,
        "splits": {}, "logs": [], "frames": frames,
    }
    with open(os.path.join(root, "manifest.json"), "w") as f:
        json.dump(manifest, f)
    return root
