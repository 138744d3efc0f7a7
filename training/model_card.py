"""Print the measured Table V / VI rows of an eval.json (train.py / evaluate.py) as Markdown, next to the
paper's TORCS row for MTUNet_1x, Det+Seg+Pose, and the issue's goals for the compact model.

    python training/model_card.py models/mtunet-compact.eval.json
"""
import json
import sys

from evaluate import PAPER_TORCS_MTUNET_1X as P

GOALS = {"det_recall": ">= 0.95", "det_ap50_pct": ">= 60", "lane_f1": ">= 0.85", "heading_mae_rad": "<= 0.006",
         "road_type_acc_pct": ">= 90"}


def ok(key, v):
    g = GOALS.get(key)
    if not g:
        return ""
    op, x = g.split()
    return "met" if (v >= float(x) if op == ">=" else v <= float(x)) else "**not met**"


def main(path):
    r = json.load(open(path))
    v, vi = r["table_v"], r["table_vi"]
    rows = [
        ("Detection recall (score >= 0.25, IoU 0.5)", "det_recall", "{:.3f}"),
        ("Detection AP50 (%)", "det_ap50_pct", "{:.2f}"),
        ("Lane recall (pixels)", "lane_recall", "{:.3f}"),
        ("Lane F1 (pixels)", "lane_f1", "{:.3f}"),
        ("Heading MAE (rad)", "heading_mae_rad", "{:.4f}"),
        ("Road-type accuracy (%)", "road_type_acc_pct", "{:.2f}"),
    ]
    print(f"Table V on the held-out tracks ({', '.join(v['tracks'])}; {v['frames']} frames, {v['det_gt_boxes']} boxes):\n")
    print("| metric | this model | paper MTUNet_1x (TORCS, Det+Seg+Pose) | goal | |")
    print("|---|---|---|---|---|")
    for name, k, f in rows:
        print(f"| {name} | {f.format(v[k])} | {P[k]} | {GOALS.get(k, '-')} | {ok(k, v[k])} |")
    print(f"\nAlso: lane precision {v['lane_precision']:.3f}; with a 1-pixel tolerance lane recall "
          f"{v['lane_recall_tol1px']:.3f}, F1 {v['lane_f1_tol1px']:.3f}.\n")
    print("Table VI:\n")
    print("| | this model | paper MTUNet_1x (Det+Seg+Pose) |")
    print("|---|---|---|")
    print(f"| Parameters | {vi['params_M']:.3f} M | {P['params_M']} M |")
    print(f"| MACs per frame | {vi['macs_G']:.3f} G | {P['macs_G']} G |")
    print(f"| FPS | {vi.get('fps', float('nan')):.1f} ({vi.get('fps_setup', '')}) | {P['fps']} (RTX 2080 Ti) |")


if __name__ == "__main__":
    main(sys.argv[1])
