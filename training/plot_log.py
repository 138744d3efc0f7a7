"""The loss curves of a training run (its log.jsonl) as a figure: one panel per loss term, the
three stages in colour, against training time.

    python training/plot_log.py runs/model/log.jsonl -o models/mtunet-compact.loss.png
"""
from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

TERMS = [("loss", "total"), ("l_s", "lane (eq. 1)"), ("l_r", "heading (eq. 2, L_R)"), ("l_c", "road type (L_C)"),
         ("obj", "objectness"), ("ciou", "1 - CIoU")]


def smooth(y: np.ndarray, n: int = 15) -> np.ndarray:
    if len(y) < n:
        return y
    k = np.ones(n) / n
    return np.convolve(np.pad(y, (n // 2, n - 1 - n // 2), mode="edge"), k, mode="valid")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log")
    p.add_argument("-o", "--out", required=True)
    a = p.parse_args(argv)
    recs = [json.loads(line) for line in open(a.log) if line.strip()]
    steps = [r for r in recs if "loss" in r and "stage" in r and "train_s" in r]
    if not steps:
        raise SystemExit(f"{a.log}: no step records with train_s (written by training/train.py)")
    start = next((r for r in recs if r.get("event") == "start"), {})
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for ax, (key, title) in zip(axes.flat, TERMS):
        for stage, colour in ((1, "tab:blue"), (2, "tab:orange"), (3, "tab:green")):
            pts = [(r["train_s"] / 60, r[key]) for r in steps if r["stage"] == stage and key in r]
            if not pts:
                continue
            t, y = map(np.array, zip(*pts))
            ax.plot(t, y, color=colour, alpha=0.25, lw=0.7)
            ax.plot(t, smooth(y), color=colour, lw=1.5, label=f"stage {stage}")
        ax.set_title(title)
        ax.set_yscale("log")
        ax.set_xlabel("training time (min)")
        ax.grid(alpha=0.3)
    axes.flat[0].legend()
    total = steps[-1]["train_s"] / 60
    fig.suptitle(f"MTUNet {start.get('backbone', '')} width {start.get('width', '')}: {total:.0f} min on "
                 f"{start.get('threads', '?')} CPU thread(s), torch {start.get('torch', '?')}, amp {start.get('amp', '?')}")
    fig.tight_layout()
    tmp = a.out + ".tmp.png"
    fig.savefig(tmp, dpi=90)
    os.replace(tmp, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
