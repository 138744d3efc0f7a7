"""Merge folders written by `vpd dataset export` into one, keeping the hard frames of some.

    merge_datasets.py --out DIR --keep BASE [--keep ...] --hard CLOSED [--hard ...]
                      [--heading 0.1] [--offset 0.5] [--easy-every 10]

A `--keep` folder goes in whole, both splits. A `--hard` folder (for example closed-loop laps
recorded with `vpd replay --record` while the model drove) goes into the train split only, keeping
the frames whose true heading error or lateral offset is beyond the thresholds and every n-th of
the rest: the states a closed loop reaches once it runs wide, which a well-driven log holds few of.

The output holds a manifest.json and one relative link per source folder; the images stay where
they are, so the sources must stay beside it. Frame ids are renumbered.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys


def load(path: str) -> dict:
    try:
        with open(os.path.join(path, "manifest.json")) as f:
            m = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        sys.exit(f"merge_datasets: {path}/manifest.json: {e}")
    if m.get("format") != "vpd-dataset":
        sys.exit(f"merge_datasets: {path}/manifest.json: format {m.get('format')!r}, expected 'vpd-dataset'")
    return m


def is_hard(f: dict, heading: float, offset: float) -> bool:
    return abs(f["heading_rad"]) > heading or abs(f["offset_m"]) > offset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--keep", action="append", default=[], help="a folder kept whole (repeatable)")
    p.add_argument("--hard", action="append", default=[], help="a folder whose hard frames are kept (repeatable)")
    p.add_argument("--heading", type=float, default=0.1, help="|heading error| above which a frame is hard, rad")
    p.add_argument("--offset", type=float, default=0.5, help="|lateral offset| above which a frame is hard, m")
    p.add_argument("--easy-every", type=int, default=10, help="keep every n-th of the other frames (0: none)")
    a = p.parse_args()
    if os.path.exists(a.out):
        sys.exit(f"merge_datasets: {a.out} exists")
    sources = [(d, False) for d in a.keep] + [(d, True) for d in a.hard]
    if not sources:
        sys.exit("merge_datasets: no --keep or --hard folder")
    tmp = a.out + ".part"  # renamed when complete; a stale one is an interrupted run's
    if os.path.lexists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    try:
        summary = merge(a, sources, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.rename(tmp, a.out)
    json.dump(summary, sys.stdout, indent=1)
    print()


def merge(a: argparse.Namespace, sources: list[tuple[str, bool]], tmp: str) -> dict:
    frames, first, counts = [], None, []
    for k, (src, hard) in enumerate(sources):
        m = load(src)
        if first is None:
            first = m
        elif (m["image_width"], m["image_height"]) != (first["image_width"], first["image_height"]):
            sys.exit(f"merge_datasets: {src}: images {m['image_width']}x{m['image_height']}, the first source's differ")
        link = f"src{k}"
        os.symlink(os.path.relpath(os.path.abspath(src), os.path.abspath(a.out)), os.path.join(tmp, link))
        kept = easy = 0
        first_frame = len(frames)
        for f in m["frames"]:
            if hard:
                if is_hard(f, a.heading, a.offset):
                    kept += 1
                else:
                    easy += 1
                    if a.easy_every <= 0 or easy % a.easy_every:
                        continue
                f = dict(f, split="train")
            f = dict(f, id=len(frames), log=f"{k}:{f['log']}", image=f"{link}/{f['image']}",
                     lane_mask=f"{link}/{f['lane_mask']}")
            frames.append(f)
        counts.append({"source": src, "hard": hard, "hard_frames": kept if hard else None,
                       "frames": len(frames) - first_frame})
    splits = {}
    for s in ("train", "test"):
        fs = [f for f in frames if f["split"] == s]
        splits[s] = {"tracks": sorted({f["track"] for f in fs}), "frames": len(fs),
                     "boxes": sum(len(f["boxes"]) for f in fs)}
    manifest = dict(first, splits=splits, frames=frames, logs=len(sources), every=None,
                    merged={"sources": counts, "heading": a.heading, "offset": a.offset, "easy_every": a.easy_every})
    with open(os.path.join(tmp, "manifest.json"), "w") as f:
        json.dump(manifest, f)
    return {"out": a.out, "splits": {s: v["frames"] for s, v in splits.items()}, "sources": counts}


if __name__ == "__main__":
    main()
