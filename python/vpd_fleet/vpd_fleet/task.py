"""What a Ray task runs on a worker: one `vpd` command line, its input's sha256, its timings.

This module imports only the standard library and is shipped to the workers by value
(`ray.cloudpickle.register_pickle_by_value`), so a node needs Ray and the vpd binary, not this
package.
"""
import hashlib
import os
import socket
import subprocess
import time


def sha256_file(path, bufsize=1 << 20):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(bufsize)
            if not b:
                return h.hexdigest()
            h.update(b)


def stat_of(path):
    """(size, mtime_ns) of a file, or None when it does not exist."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


def run_job(job):
    """Runs `job["argv"]` (a vpd command line) and reports what happened; never raises for a
    failing vpd (the driver decides about retries), only for a worker that cannot run it at all."""
    t0 = time.time()
    out = {"host": socket.gethostname(), "pid": os.getpid(), "nice": os.nice(0), "started": t0}
    if job.get("input") and job.get("hash_input", True):
        try:
            out["input_sha256"] = sha256_file(job["input"])
            out["input_stat"] = stat_of(job["input"])
        except OSError as e:
            out.update(rc=None, error=f"{job['input']}: {e.strerror or e}", wall_s=time.time() - t0)
            return out
    out["hash_s"] = time.time() - t0
    if job.get("output"):
        os.makedirs(os.path.dirname(job["output"]) or ".", exist_ok=True)
    env = dict(os.environ)
    env.update(job.get("env") or {})
    t1 = time.time()
    try:
        # No preexec_fn (a death signal for vpd): it makes every spawn fork the worker, 8 ms a
        # task; Ray itself ends a dead worker's children (tests/python/test_fleet.py, the killed
        # driver).
        p = subprocess.run(job["argv"], capture_output=True, text=True, env=env, cwd=job.get("cwd"))
    except OSError as e:
        out.update(rc=None, error=f"{job['argv'][0]}: {e.strerror or e}", wall_s=time.time() - t0)
        return out
    out["vpd_s"] = time.time() - t1
    out["rc"] = p.returncode
    out["stdout"] = p.stdout[-200_000:]
    out["stderr"] = p.stderr[-4000:]
    if job.get("output"):
        out["output_stat"] = stat_of(job["output"])
    out["wall_s"] = time.time() - t0
    return out
