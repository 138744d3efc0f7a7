"""The three passes as Python functions (the CLI in cli.py calls them): each builds one job per
log or sweep cell, runs them as Ray tasks (core.run_jobs) and returns the summary."""
import json
import os
import pathlib
import subprocess

from . import core
from .task import sha256_file

# Flags the fleet sets on each task; a user's own value wins.
PERF_FLAGS = ("--sessions", "--threads")


def _without_perf(flags):
    """The flags that make an output what it is: without --sessions / --threads (and their values),
    which change only how fast it is made."""
    out, skip = [], False
    for f in flags:
        if skip:
            skip = False
        elif f in PERF_FLAGS:
            skip = True
        elif not f.startswith(tuple(p + "=" for p in PERF_FLAGS)):
            out.append(f)
    return out


def _task_env(cpus_per_task):
    # rayon (decode, post-processing, sweeps) and ONNX Runtime sized to the task's CPUs, not the
    # node's: Ray runs several tasks on a node at once.
    n = str(cpus_per_task)
    return {"RAYON_NUM_THREADS": n, "OMP_NUM_THREADS": n, "OMP_WAIT_POLICY": "PASSIVE"}


def _logs(logs, out, name_of):
    """(resolved log, output) pairs; refuses missing logs, two logs with one output name and an
    output that is an input."""
    seen, pairs = {}, []
    ins = {pathlib.Path(l).resolve() for l in logs}
    for l in logs:
        p = pathlib.Path(l).resolve()
        if not p.is_file():
            raise core.UsageError(f"{l}: no such file")
        key, o = name_of(p)
        if key in seen and seen[key] != p:
            raise core.UsageError(f"{seen[key]} and {p} would both write {o}: give logs of distinct names")
        if o in ins:
            raise core.UsageError(f"the output {o} of {l} is an input: choose another --out")
        if key not in seen:
            seen[key] = p
            pairs.append((key, p, o))
    return pairs


def _refuse_foreign(manifest, pairs, force):
    """An existing output that this fleet folder's manifest does not know is replaced only with
    --force (vpd's rule: an existing output is replaced only with --force)."""
    if force:
        return
    for key, _, o in pairs:
        if o.exists() and key not in manifest.runs:
            raise core.UsageError(f"output {o} exists and is not in {manifest.path}: pass --force to overwrite it")


def _json_stdout(res):
    try:
        return json.loads(res.get("stdout") or "")
    except ValueError:
        return None


def infer(logs, out, *, model=None, vpd_args=(), retries=2, cpus_per_task=1, force=False, quiet=False, vpd_bin=None, address=None, num_cpus=None):
    """`vpd infer` on every log, one task each: DIR/<the log's file name>."""
    exe = core.find_vpd(vpd_bin)
    version = core.vpd_version(exe)
    model = core.find_model(model, exe)
    out = pathlib.Path(out).resolve()
    pairs = _logs(logs, out, lambda p: (p.name, out / p.name))
    out.mkdir(parents=True, exist_ok=True)
    manifest = core.Manifest(out, "infer")
    _refuse_foreign(manifest, pairs, force)
    model_sha = sha256_file(model)
    flags = list(vpd_args)
    perf = [] if _without_perf(flags) != flags else ["--sessions", str(cpus_per_task), "--threads", "1"]
    settings = {"vpd": version, "model": str(model), "model_sha256": model_sha, "flags": _without_perf(flags)}
    manifest.data.update(vpd={"path": exe, "version": version}, model={"path": str(model), "sha256": model_sha},
                         out=str(out))

    def parse(res, status):
        r = _json_stdout(res or {}) or {}
        keep = {k: r[k] for k in ("frames", "processed", "skipped", "lanes_valid", "fps", "model_sha256") if k in r}
        return {"report": keep} if keep else {}

    def check(res):
        r = _json_stdout(res)
        if r is not None and r.get("model_sha256") not in (None, model_sha):
            return f"the task's model {model} has sha256 {r['model_sha256']}, the driver's {model_sha}: not the same file on every node"
        return None

    jobs = [{
        "key": key, "input": str(p), "output": str(o), "settings": settings,
        "argv": [exe, "-q", "infer", str(p), "-o", str(o), "--force", "--model", str(model), "--json", *perf, *flags],
        "env": _task_env(cpus_per_task), "parse": parse, "check": check,
    } for key, p, o in pairs]
    return core.run_jobs(jobs, manifest, retries=retries, cpus_per_task=cpus_per_task, quiet=quiet, address=address, num_cpus=num_cpus, desc="infer")


def replay(logs, out, *, vpd_args=(), retries=2, cpus_per_task=1, force=False, quiet=False, vpd_bin=None, address=None, num_cpus=None):
    """Open-loop `vpd replay` of every log, one task each, into one Hive table:
    DIR/log=<the log's stem>/part-0.parquet."""
    exe = core.find_vpd(vpd_bin)
    version = core.vpd_version(exe)
    out = pathlib.Path(out).resolve()

    def name_of(p):
        stem = p.stem
        if "=" in stem:
            raise core.UsageError(f"{p}: a log name with '=' cannot be a Hive partition value")
        return stem, out / f"log={stem}" / "part-0.parquet"

    pairs = _logs(logs, out, name_of)
    out.mkdir(parents=True, exist_ok=True)
    manifest = core.Manifest(out, "replay")
    _refuse_foreign(manifest, pairs, force)
    flags = list(vpd_args)
    settings = {"vpd": version, "flags": flags}
    manifest.data.update(vpd={"path": exe, "version": version}, out=str(out))

    def parse(res, status):
        r = _json_stdout(res or {}) or {}
        return {"outcome": r["outcome"]} if "outcome" in r else {}

    jobs = [{
        "key": key, "input": str(p), "output": str(o), "settings": settings,
        "argv": [exe, "-q", "replay", str(p), "-o", str(o), "--force", "--json", *flags],
        "env": _task_env(cpus_per_task), "parse": parse,
    } for key, p, o in pairs]
    return core.run_jobs(jobs, manifest, retries=retries, cpus_per_task=cpus_per_task, quiet=quiet, address=address, num_cpus=num_cpus, desc="replay")


def plan_sweep(exe, sweep_args, out):
    """vpd's own list of the grid's cells and where each stands (`vpd sweep --plan`): the cell
    names and the resume rule are the binary's."""
    p = subprocess.run([exe, "sweep", *sweep_args, "-o", str(out), "--plan"], capture_output=True, text=True)
    if p.returncode != 0:
        raise core.UsageError(f"vpd sweep {' '.join(sweep_args)}: {p.stderr.strip()}")
    return json.loads(p.stdout)


def sweep(sweep_args, out, *, retries=2, cpus_per_task=1, quiet=False, vpd_bin=None, address=None, num_cpus=None):
    """`vpd sweep` with one task per cell (`vpd sweep ... --cell I`): the same Hive layout and
    resume rules as the local sweep, so `vpd report DIR` reads the result."""
    exe = core.find_vpd(vpd_bin)
    version = core.vpd_version(exe)
    out = pathlib.Path(out).resolve()
    sweep_args = list(sweep_args)
    plan = plan_sweep(exe, sweep_args, out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = core.Manifest(out, "sweep")
    inputs = {}
    for i in plan.get("inputs") or []:
        inputs[i] = sha256_file(i) if os.path.isfile(i) else None
    manifest.data.update(vpd={"path": exe, "version": version}, out=str(out), flags=sweep_args, inputs=inputs)

    def parse(res, status):
        r = _json_stdout(res or {}) or {}
        ran = r.get("ran") or []
        return {"outcome": ran[0]["outcome"]} if ran else {}

    def check(res):
        r = _json_stdout(res)
        if r is None:
            return "vpd sweep printed no JSON summary"
        if r.get("failed"):
            return "; ".join(f["error"] for f in r["failed"])
        return None

    jobs = []
    for c in plan["cells"]:
        state = {"missing": "new", "finished": "finished"}.get(c["state"], c["changes"])
        jobs.append({
            "key": c["partition"], "output": c["path"], "settings": {"vpd": version, "config": c["config"]},
            "state": state, "index": c["index"],
            "argv": [exe, "-q", "sweep", *sweep_args, "-o", str(out), "--cell", str(c["index"]), "-j", "1", "--json"],
            "env": _task_env(cpus_per_task), "parse": parse, "check": check,
        })
    return core.run_jobs(jobs, manifest, retries=retries, cpus_per_task=cpus_per_task, quiet=quiet, address=address, num_cpus=num_cpus, desc="sweep")
