"""Where a model's inference time goes, per operator type, from ONNX Runtime's own profiler.

    python training/profile_ops.py MODEL.onnx [MODEL.int8.onnx ...] [--runs 20] [--threads 1] [--json]

Each model runs `--runs` times at batch 1 on one random 228x228 frame (the time of a convolution
does not depend on the pixel values) after two warm-up runs, with the session options of `vpd infer`
(spinning off, graph optimisation on: the profile is of the graph ORT actually runs, after its
fusions and layout changes). Prints, per model, the milliseconds per run of each operator type
(summed over its nodes, the ORT kernel name, so QLinearConv and Conv are told apart), their share,
the node count, and the total against the wall time of the runs; `--json` prints the same as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from quantize import session  # noqa: E402  (the session options of `vpd infer`, one home)


def profile(path: str, runs: int, threads: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="vpd-profile-") as work:
        s = session(path, threads, profile_prefix=os.path.join(work, "p"))
        x = np.random.default_rng(0).random((1, 3, 228, 228), dtype=np.float32)
        for _ in range(2):
            s.run(None, {"image": x})
        # The warm-up runs are in the profile too: kept apart by their run index below.
        t0 = time.perf_counter()
        for _ in range(runs):
            s.run(None, {"image": x})
        wall_ms = (time.perf_counter() - t0) * 1e3 / runs
        trace = s.end_profiling()
        with open(trace) as f:
            events = json.load(f)
    # Node events of the timed runs: ORT numbers each model_run; skip the first two.
    run_starts = sorted(e["ts"] for e in events if e.get("cat") == "Session" and e.get("name") == "model_run")
    first_timed = run_starts[2] if len(run_starts) > 2 else 0
    by_op: dict[str, list] = defaultdict(lambda: [0.0, set()])
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time") or e["ts"] < first_timed:
            continue
        op = e.get("args", {}).get("op_name", "?")
        by_op[op][0] += e["dur"] / 1e3
        by_op[op][1].add(e["name"])
    total = sum(v[0] for v in by_op.values()) / runs
    ops = sorted(({"op": k, "ms": v[0] / runs, "nodes": len(v[1])} for k, v in by_op.items()),
                 key=lambda r: -r["ms"])
    for r in ops:
        r["share"] = r["ms"] / total if total > 0 else 0.0
    return {"model": path, "threads": threads, "runs": runs, "wall_ms": wall_ms, "kernel_ms": total, "ops": ops}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models", nargs="+", help="ONNX models with the contract's input `image` [N,3,228,228]")
    p.add_argument("--runs", type=int, default=20, help="timed runs per model")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads")
    p.add_argument("--json", action="store_true", help="print JSON")
    a = p.parse_args(argv)
    if a.runs < 1:
        p.error("--runs: at least 1")
    out = []
    for m in a.models:
        if not os.path.isfile(m):
            print(f"profile_ops: {m}: not found", file=sys.stderr)
            return 2
        out.append(profile(m, a.runs, a.threads))
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    for r in out:
        print(f"{r['model']}: {r['wall_ms']:.1f} ms per run (kernels {r['kernel_ms']:.1f} ms), "
              f"{r['threads']} thread(s), {r['runs']} runs")
        for o in r["ops"]:
            if o["share"] < 0.005:
                continue
            print(f"  {o['op']:<24} {o['ms']:8.2f} ms {100 * o['share']:5.1f} %  {o['nodes']:3d} nodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
