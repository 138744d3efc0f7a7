"""The fleet runner's cost on one machine (issue 16): the same work through `python -m vpd_fleet`
(a local Ray cluster of --cpus CPUs) and through plain vpd, in one run, interleaved:

- infer: LOGS synthetic logs; two `vpd infer` processes at a time (fed from a queue) with the
  task's flags (--sessions 1 --threads 1, RAYON_NUM_THREADS=1), the same two with vpd's defaults
  (2 sessions each), and the fleet (one task per log, 1 CPU each);
- sweep: a grid (4 controllers x 2 speeds, full lap of track-a) by `vpd sweep -j 2` and by the
  fleet (one `vpd sweep --cell I` task per cell);
- per-task overhead: TASKS tasks that each run `vpd --version` through the fleet's task function,
  against the same spawns in a local pool of 2 threads.

Ray's start-up is timed apart and not in the passes (a cluster is started once per session).
Usage: benches/fleet.sh [RUNS] [LOGS] [SECONDS_PER_LOG]
"""
import argparse
import concurrent.futures as cf
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python" / "vpd_fleet"))
import vpd_fleet  # noqa: E402
from vpd_fleet import task as fleet_task  # noqa: E402

SWEEP = ["--controllers", "vpc-cilqr,cilqr,vpc-sqp,sqp", "--tracks", "track-a", "--speeds", "76,80"]


def pool(cmds, env, n=2):
    with cf.ThreadPoolExecutor(n) as ex:
        for p in ex.map(lambda c: subprocess.run(c, env=env, capture_output=True, text=True), cmds):
            assert p.returncode == 0, p.stderr


def timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--tasks", type=int, default=100)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    exe = os.environ["VPD_BIN"]
    work = pathlib.Path(tempfile.mkdtemp(prefix="vpd-fleet-bench-"))
    logs = []
    for i in range(a.logs):
        p = work / f"log{i}.mcap"
        subprocess.run([exe, "-q", "synth", "--track", "track-b", "--duration", str(a.seconds), "--seed", str(i + 1),
                        "-o", str(p)], check=True)
        logs.append(p)
    frames = int(a.logs * a.seconds * 20)
    t = time.perf_counter()
    vpd_fleet.connect("local", num_cpus=a.cpus)
    import ray

    # The first tasks start the workers' Python processes: part of the start-up, not of a pass.
    warm = ray.remote(fleet_task.run_job).options(num_cpus=1, max_retries=0)
    ray.get([warm.remote({"argv": [exe, "--version"]}) for _ in range(a.cpus)])
    ray_start = time.perf_counter() - t

    base_env = dict(os.environ)
    task_env = dict(os.environ, RAYON_NUM_THREADS="1", OMP_NUM_THREADS="1")
    res = {k: [] for k in ("infer_procs_task_flags", "infer_procs_defaults", "infer_fleet",
                           "sweep_j2", "sweep_fleet", "spawn_pool", "spawn_fleet")}
    for r in range(a.runs):
        def out(name):
            d = work / f"{name}-{r}"
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir()
            return d

        o = out("procs1")
        res["infer_procs_task_flags"].append(timed(lambda: pool(
            [[exe, "-q", "infer", str(l), "-o", str(o / l.name), "--sessions", "1", "--threads", "1"] for l in logs], task_env)))
        o2 = out("procs2")
        res["infer_procs_defaults"].append(timed(lambda: pool(
            [[exe, "-q", "infer", str(l), "-o", str(o2 / l.name)] for l in logs], base_env)))
        o3 = work / f"fleet-{r}"
        res["infer_fleet"].append(timed(lambda: vpd_fleet.infer(logs, o3, quiet=True)))
        s1 = work / f"sweep-j2-{r}"
        res["sweep_j2"].append(timed(lambda: subprocess.run([exe, "-q", "sweep", *SWEEP, "-j", "2", "-o", str(s1)], check=True)))
        s2 = work / f"sweep-fleet-{r}"
        res["sweep_fleet"].append(timed(lambda: vpd_fleet.sweep(SWEEP, s2, quiet=True)))
        res["spawn_pool"].append(timed(lambda: pool([[exe, "--version"]] * a.tasks, base_env)))
        remote = ray.remote(fleet_task.run_job).options(num_cpus=1, max_retries=0)
        res["spawn_fleet"].append(timed(lambda: ray.get([remote.remote({"argv": [exe, "--version"]}) for _ in range(a.tasks)])))
        print(f"run {r + 1}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in res.items()), file=sys.stderr, flush=True)
    ray.shutdown()
    med = {k: statistics.median(v) for k, v in res.items()}
    # The best run of each is the cost without the interference of a shared machine (other work
    # comes and goes between runs); the median is shown beside it.
    best = {k: min(v) for k, v in res.items()}
    cells = 8
    print(f"\nvpd_fleet vs plain vpd, {a.cpus} CPUs, {a.runs} runs interleaved: best / median (each run); "
          f"Ray start-up (cluster and first workers) {ray_start:.1f} s\n")
    print("| work | plain vpd | fleet | fleet / plain, best (median) |")
    print("|---|---|---|---|")

    def row(name, base, fleet, unit):
        b = ", ".join(f"{x:.2f}" for x in res[base])
        f = ", ".join(f"{x:.2f}" for x in res[fleet])
        print(f"| {name} | {best[base]:.2f} / {med[base]:.2f} s ({b}) | {best[fleet]:.2f} / {med[fleet]:.2f} s ({f}) | "
              f"{best[fleet] / best[base]:.3f} ({med[fleet] / med[base]:.3f}) |")

    row(f"infer {a.logs} logs x {int(a.seconds * 20)} frames ({frames} frames), 2 processes with the task's flags", "infer_procs_task_flags", "infer_fleet", "s")
    row(f"infer, the same, 2 processes with vpd's defaults (2 sessions each)", "infer_procs_defaults", "infer_fleet", "s")
    row(f"sweep {cells} cells (4 controllers x 76, 80 km/h, a lap of track-a), vpd sweep -j 2", "sweep_j2", "sweep_fleet", "s")
    row(f"{a.tasks} x `vpd --version` (2 at a time)", "spawn_pool", "spawn_fleet", "s")
    per_task = (best["spawn_fleet"] - best["spawn_pool"]) / a.tasks * a.cpus
    print(f"\nper-task overhead of the fleet (Ray's scheduling and the task function, CPU-time per task on {a.cpus} CPUs): "
          f"{1000 * per_task:.1f} ms; infer throughput {frames / best['infer_fleet']:.0f} frames/s fleet, "
          f"{frames / best['infer_procs_task_flags']:.0f} with 2 processes (best runs)")
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps({"runs": res, "median": med, "best": best, "ray_start_s": ray_start,
                                                    "per_task_overhead_s": per_task, "frames": frames}, indent=1))
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
