"""The driver: finding vpd and the model, connecting to Ray, the manifest, resume, retries and
progress, shared by the three passes (infer, replay, sweep)."""
import datetime
import json
import logging
import os
import pathlib
import shutil
import subprocess
import sys
import time

from . import task as _task

FLEET_VERSION = "0.1.0"
MANIFEST = "manifest.json"
DEFAULT_MODEL = "models/mtunet-compact.onnx"
# A failure that is vpd's verdict on its input (an exit code: 1 an error such as a corrupt log, 2
# usage, 3 a check that failed) is reported at once: running it again gives the same. A task
# killed by a signal, a worker or node lost, or a vpd that did not start is tried again, up to
# --retries times.
class UsageError(Exception):
    """A bad command line or input list: exit 2, nothing run."""


class ClusterError(Exception):
    """No Ray cluster at the address given (or none could be started): exit 1, nothing run."""


def find_vpd(explicit=None):
    """The vpd binary: `explicit`, else $VPD_BIN, else `vpd` on PATH (absolute: every task runs
    the same file, which on a cluster must exist at this path on every node)."""
    b = explicit or os.environ.get("VPD_BIN") or shutil.which("vpd")
    if not b or not os.path.isfile(b):
        raise UsageError("no vpd binary: set VPD_BIN or put vpd on PATH (cargo build --release --bin vpd)")
    return os.path.abspath(b)


def vpd_version(exe):
    p = subprocess.run([exe, "--version"], capture_output=True, text=True)
    if p.returncode != 0:
        raise UsageError(f"{exe} --version failed ({p.returncode}): {p.stderr.strip()}")
    return p.stdout.strip()


def find_model(flag, exe):
    """The model vpd would use (cli/src/paths.rs): --model, else $VPD_MODEL, else the shipped
    model in $VPD_ROOT, the working directory or its parents, or beside the binary. Resolved here
    once, so every task is given the same file and the manifest records its sha256."""
    if flag:
        p = pathlib.Path(flag)
        if not p.is_file():
            raise UsageError(f"--model {flag}: no such file")
        return p.resolve()
    if os.environ.get("VPD_MODEL"):
        return find_model(os.environ["VPD_MODEL"], exe)
    cands = []
    if os.environ.get("VPD_ROOT"):
        cands.append(pathlib.Path(os.environ["VPD_ROOT"]) / DEFAULT_MODEL)
    cwd = pathlib.Path.cwd()
    cands += [d / DEFAULT_MODEL for d in [cwd, *cwd.parents]]
    b = pathlib.Path(exe).resolve().parent
    for d in [b, *b.parents]:
        cands += [d / DEFAULT_MODEL, d / "share/vpd" / DEFAULT_MODEL]
    for c in cands:
        if c.is_file():
            return c.resolve()
    raise UsageError(f"no --model given and {DEFAULT_MODEL} not found ($VPD_ROOT, the working directory, beside {exe})")


def connect(address=None, num_cpus=None):
    """Joins a Ray cluster: `address` "local" (or None without $RAY_ADDRESS) starts one on this
    machine (`num_cpus`, default all cores; 127.0.0.1), "auto" joins the cluster `ray start`
    began here, "ray://HOST:PORT" a remote one through Ray Client, any other a GCS address. An
    already initialised Ray (a test's, a notebook's) is used as it is. Returns whether this call
    started Ray (and so should shut it down)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    ray.cloudpickle.register_pickle_by_value(_task)
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    kw = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    if address == "local":
        # A cluster of this machine alone talks over the loopback: Ray would otherwise advertise
        # the machine's outward address (it turns a given 127.0.0.1 into that address unless
        # clusters are off, as on macOS; ray_constants is read when the address is looked up).
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
        # Ray starts its workers at nice 15 (and vpd inherits it): on a machine that does other
        # work too, the tasks then get a fraction of the CPU that plain vpd gets. A cluster of
        # our own runs them at the driver's priority.
        ray.init(address="local", num_cpus=num_cpus, object_store_memory=128 << 20, _node_ip_address="127.0.0.1",
                 _system_config={"worker_niceness": 0}, **kw)
    else:
        kw.pop("include_dashboard")
        target = address
        if address == "auto":
            try:  # the address `ray start` recorded on this node
                from ray._private.services import canonicalize_bootstrap_address

                target = canonicalize_bootstrap_address(address) or address
            except Exception:
                pass
        if not address.startswith("ray://") and _loopback(target):
            # A cluster on the loopback: this driver is on its node and must say so by that
            # address too, or it waits for a raylet at the machine's outward address.
            from ray._private import ray_constants

            ray_constants.ENABLE_RAY_CLUSTER = False
            kw["_node_ip_address"] = "127.0.0.1"
        try:
            ray.init(address=address, **kw)
        except Exception as e:  # Ray raises ConnectionError, ValueError... by case
            raise ClusterError(f"cannot join the Ray cluster at {address}: {e}") from e
    return True


def _loopback(address):
    host = address.rsplit(":", 1)[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")


def now():
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


class Manifest:
    """DIR/manifest.json: what the fleet ran, per log or cell, with its inputs' sha256s, settings,
    status, attempts and timings. Each finished log is appended to DIR/.manifest.journal at once
    and the manifest rewritten (beside, then renamed) at most once a second and at the end, so a
    killed driver loses nothing and a fleet of many logs does not rewrite a large file per log;
    the next run folds the journal in. Entries of runs not in this invocation are kept, so a
    folder can be filled by several invocations."""

    def __init__(self, out_dir, command):
        self.path = pathlib.Path(out_dir) / MANIFEST
        self.journal = self.path.with_name(".manifest.journal")
        self.data = {"vpd_fleet": FLEET_VERSION, "command": command, "runs": {}}
        if self.path.exists():
            try:
                old = json.loads(self.path.read_text())
            except (OSError, ValueError) as e:
                raise UsageError(f"{self.path}: cannot be read ({e}): move it away to start afresh")
            if old.get("command") != command:
                raise UsageError(f"{self.path} is a manifest of `{old.get('command')}`, not `{command}`: choose another --out")
            self.data.update(old)
        if self.journal.exists():
            for line in self.journal.read_text().splitlines():
                try:
                    e = json.loads(line)
                except ValueError:  # the last line of a driver killed while writing it
                    continue
                self.data["runs"][e["key"]] = e
        self._saved = 0.0

    @property
    def runs(self):
        return self.data["runs"]

    def record(self, entry):
        self.runs[entry["key"]] = entry
        with open(self.journal, "a") as f:
            f.write(json.dumps(entry, sort_keys=True) + "\n")
        if time.time() - self._saved >= 1.0:
            self.save()

    def save(self):
        self.data["updated"] = now()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.data, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, self.path)
        self.journal.unlink(missing_ok=True)  # everything in it is in the manifest now
        self._saved = time.time()


def input_changes(entry, job):
    """Why a job recorded as finished in `entry` has to run again (empty: it is finished). The
    input is compared by size and mtime first and, where those moved, by its sha256."""
    why = []
    if entry.get("status") != "ok":
        return [f"it {entry.get('status', 'did not finish')} before"]
    old, new = entry.get("settings") or {}, job["settings"]
    for k in sorted(set(old) | set(new)):
        if old.get(k) != new.get(k):
            a, b = old.get(k), new.get(k)
            if k.endswith("sha256"):
                a, b = (a or "none")[:12], (b or "none")[:12]
            why.append(f"{k} {a} -> {b}")
    if job.get("input"):
        st = _task.stat_of(job["input"])
        if st is None:
            raise UsageError(f"{job['input']}: no such file")
        if st != entry.get("input_stat"):
            sha = _task.sha256_file(job["input"])
            if sha != entry.get("input_sha256"):
                why.append("input sha256 changed")
            else:
                entry["input_stat"] = st  # touched, same bytes
    if _task.stat_of(job["output"]) != entry.get("output_stat"):
        why.append("output missing or changed since")
    return why


def progress(total, initial, desc, quiet):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency; a bare Ray install still runs
        tqdm = None
    if tqdm is None or quiet:
        return None
    # disable=None: no bar where stderr is not a terminal (CI logs); failures are printed anyway.
    return tqdm(total=total, initial=initial, desc=desc, unit="task", file=sys.stderr, dynamic_ncols=True, disable=None)


def run_jobs(jobs, manifest, *, retries=2, cpus_per_task=1, quiet=False, desc="fleet", address=None, num_cpus=None):
    """Runs the jobs that are not finished as Ray tasks (one each, `cpus_per_task` CPUs) and
    records each in the manifest as it ends (a job recorded as finished, with the same inputs and
    settings, is skipped: input_changes). A task killed, lost or not started is tried again up to
    `retries` times; vpd's own exit code is its verdict, recorded at once. A failed job is
    recorded as failed and the other jobs go on. Ray is joined (connect: `address`, `num_cpus`)
    only when there is something to run, and shut down after if this call started it. Returns the
    summary."""

    todo, skipped, changed = [], [], []
    for job in jobs:
        entry = manifest.runs.get(job["key"])
        # job["state"], where the caller decided (a sweep: vpd's own plan): "finished", "new" or
        # the list of what changed. Else the manifest decides.
        state = job.get("state")
        if state is None:
            state = "new" if entry is None else (input_changes(entry, job) or "finished")
        if state == "finished":
            skipped.append(job["key"])
            continue
        if state != "new":
            changed.append((job["key"], state))
        todo.append(job)
    for key, why in changed:
        print(f"{key}: running it again ({', '.join(why)})", file=sys.stderr)
    t0 = time.time()
    if not todo:
        return _summary(jobs, skipped, [], [], changed, t0, manifest, None, cpus_per_task, retries)
    started = connect(address, num_cpus)
    import ray

    try:
        return _run(todo, jobs, skipped, changed, manifest, retries, cpus_per_task, quiet, desc, t0)
    finally:
        if started:
            ray.shutdown()


def _summary(jobs, skipped, ran, failed, changed, t0, manifest, cpus, cpus_per_task, retries):
    manifest.data["last_run"] = {
        "finished_at": now(), "wall_s": round(time.time() - t0, 3), "jobs": len(jobs),
        "skipped": len(skipped), "ran": len(ran), "failed": len(failed),
        "cluster_cpus": cpus, "cpus_per_task": cpus_per_task, "retries": retries,
    }
    manifest.save()
    return {
        "jobs": len(jobs), "skipped": sorted(skipped), "ran": sorted(ran), "failed": sorted(failed),
        "changed": [{"key": k, "changes": w} for k, w in changed], "wall_s": time.time() - t0,
        "manifest": str(manifest.path),
    }


def _run(todo, jobs, skipped, changed, manifest, retries, cpus_per_task, quiet, desc, t0):
    import ray

    remote = ray.remote(_task.run_job).options(num_cpus=cpus_per_task, max_retries=0)
    bar = progress(len(jobs), len(skipped), desc, quiet)
    # A bounded number of tasks in flight, so that a fleet of 100,000 logs does not sit in the
    # driver's memory as futures at once; enough to keep every CPU of the cluster busy.
    cpus = int(ray.cluster_resources().get("CPU", 1))
    limit = max(16, 4 * cpus // max(1, cpus_per_task))
    queue = list(todo)
    queue.reverse()
    pending = {}
    attempts = {j["key"]: [] for j in todo}
    failed, ran = [], []

    def say(msg):
        if quiet:
            return
        if bar is not None and not bar.disable:
            bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr, flush=True)

    def submit(job):
        # Only what the worker needs travels (not the driver's parse/check functions).
        spec = {k: job[k] for k in ("argv", "input", "output", "env", "hash_input", "cwd") if k in job}
        pending[remote.remote(spec)] = (job, time.time())

    def finish(job, status, res, error=None):
        e = manifest.runs.get(job["key"], {})
        e.update(
            key=job["key"], input=job.get("input"), output=job["output"], settings=job["settings"],
            status=status, attempts=attempts[job["key"]], finished_at=now(),
        )
        if res:
            for k in ("input_sha256", "input_stat", "output_stat", "host", "nice", "wall_s", "vpd_s", "hash_s"):
                if k in res:
                    e[k] = res[k]
        if job.get("parse"):
            e.update(job["parse"](res, status) or {})
        e["error"] = error  # None when it finished: every entry has the same keys
        manifest.record(e)
        (ran if status == "ok" else failed).append(job["key"])
        if bar is not None:
            bar.update(1)
        if status != "ok":
            say(f"{job['key']}: FAILED: {error}")

    while queue or pending:
        while queue and len(pending) < limit:
            submit(queue.pop())
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in ready:
            job, t_sub = pending.pop(ref)
            try:
                res = ray.get(ref)
                err = res.get("error")
                rc = res.get("rc")
                if err is None and rc != 0:
                    err = (f"vpd killed by signal {-rc}" if rc is not None and rc < 0
                           else f"vpd exited {rc}: {last_lines(res.get('stderr', ''))}")
                if err is None and job.get("check"):
                    err = job["check"](res)
            except Exception as e:  # the worker or its node died (Ray's own errors)
                res, rc = None, None
                err = f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"
            attempts[job["key"]].append({
                "rc": rc, "error": err, "task_s": round(time.time() - t_sub, 4),
                "host": (res or {}).get("host"),
            })
            if err is None:
                finish(job, "ok", res)
            elif (rc is not None and rc > 0) or len(attempts[job["key"]]) > retries:
                finish(job, "failed", res, err)
            else:
                say(f"{job['key']}: {err}: trying again ({len(attempts[job['key']])} of {retries} retries)")
                submit(job)
    if bar is not None:
        bar.close()
    return _summary(jobs, skipped, ran, failed, changed, t0, manifest, cpus, cpus_per_task, retries)


def last_lines(text, n=3):
    lines = [l for l in text.strip().splitlines() if l.strip()]
    return " | ".join(lines[-n:]) if lines else "(no message)"
