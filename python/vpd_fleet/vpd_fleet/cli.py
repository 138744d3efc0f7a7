"""python -m vpd_fleet {infer,replay,sweep}: vpd's batch passes as Ray tasks.

    python -m vpd_fleet infer LOG... --out DIR [--model M] [--address auto|local|ray://...] [-- VPD_INFER_FLAGS]
    python -m vpd_fleet replay LOG... --out DIR [--controller C] [--speed KMH] [-- VPD_REPLAY_FLAGS]
    python -m vpd_fleet sweep [the flags of vpd sweep] --out DIR [--address ...]

Exit codes: 0 every log or cell finished, 1 some failed (each named, the others finished) or
no cluster at --address, 2 usage (a bad flag, a missing log, a refused output; nothing run).
"""
import argparse
import json
import sys

from . import core, passes


def _common(p):
    g = p.add_argument_group("fleet")
    g.add_argument("--out", "-o", "--output", dest="out", required=True, metavar="DIR", help="output folder (created or continued)")
    g.add_argument("--address", default=None,
                   help="Ray cluster: local (start one here; the default without $RAY_ADDRESS), auto (the one `ray start` began), "
                        "ray://HOST:PORT (Ray Client) or a GCS address HOST:PORT")
    g.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local cluster (default: the cores)")
    g.add_argument("--cpus-per-task", type=int, default=1, help="CPUs each task reserves and vpd's threads in it (default 1)")
    g.add_argument("--retries", type=int, default=2, help="times a failed task is tried again before it is reported (default 2)")
    g.add_argument("--vpd", default=None, metavar="BIN", help="the vpd binary (default $VPD_BIN, else vpd on PATH)")
    g.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    g.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")


def parser():
    ap = argparse.ArgumentParser(prog="python -m vpd_fleet", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("infer", help="vpd infer, one task per log: DIR/<log file name>",
                       description="vpd infer on each log, one Ray task per log; flags after -- go to vpd infer")
    p.add_argument("logs", nargs="+", metavar="LOG")
    p.add_argument("--model", default=None, help="ONNX model (default as vpd: $VPD_MODEL, else the shipped model)")
    p.add_argument("--force", action="store_true", help="overwrite outputs in DIR that its manifest does not know")
    _common(p)
    p = sub.add_parser("replay", help="open-loop vpd replay, one task per log: DIR/log=<stem>/part-0.parquet",
                       description="open-loop vpd replay of each log into one Hive table; flags after -- go to vpd replay")
    p.add_argument("logs", nargs="+", metavar="LOG")
    p.add_argument("--controller", default=None)
    p.add_argument("--speed", default=None)
    p.add_argument("--latency", default=None)
    p.add_argument("--seed", default=None)
    p.add_argument("--force", action="store_true", help="overwrite outputs in DIR that its manifest does not know")
    _common(p)
    p = sub.add_parser("sweep", help="vpd sweep, one task per cell (every flag of vpd sweep)",
                       description="vpd sweep with one Ray task per cell; every other flag goes to vpd sweep")
    p.add_argument("--jobs", "-j", default=None, help=argparse.SUPPRESS)
    _common(p)
    return ap


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = parser()
    if argv[:1] == ["sweep"]:
        a, unknown = ap.parse_known_args(argv)
        extra = unknown + extra
        for f in ("--plan", "--cell", "--json"):
            if any(x == f or x.startswith(f + "=") for x in extra):
                ap.error(f"sweep: {f} is the fleet's own (each task runs one --cell)")
        if a.jobs is not None:
            print("sweep: -j ignored: the cluster's CPUs decide how many cells run at once", file=sys.stderr)
    else:
        a = ap.parse_args(argv)
    try:
        common = dict(retries=a.retries, cpus_per_task=a.cpus_per_task, quiet=a.quiet, vpd_bin=a.vpd,
                      address=a.address, num_cpus=a.num_cpus)
        if a.command == "infer":
            s = passes.infer(a.logs, a.out, model=a.model, vpd_args=extra, force=a.force, **common)
        elif a.command == "replay":
            flags = []
            for name in ("controller", "speed", "latency", "seed"):
                if getattr(a, name) is not None:
                    flags += [f"--{name}", str(getattr(a, name))]
            s = passes.replay(a.logs, a.out, vpd_args=flags + extra, force=a.force, **common)
        else:
            s = passes.sweep(extra, a.out, **common)
    except core.UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except core.ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(
        f"{a.command}: {s['jobs']} {'cells' if a.command == 'sweep' else 'logs'}, {len(s['skipped'])} already finished, "
        f"{len(s['ran'])} run, {len(s['failed'])} failed in {s['wall_s']:.1f} s: {a.out} (manifest {s['manifest']})",
        file=sys.stderr,
    )
    if s["failed"]:
        m = json.load(open(s["manifest"]))["runs"]
        for k in s["failed"]:
            print(f"failed: {k}: {m[k].get('error')} ({len(m[k].get('attempts', []))} attempts)", file=sys.stderr)
    if a.json:
        print(json.dumps(s, indent=1))
    return 1 if s["failed"] else 0
