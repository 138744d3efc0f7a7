#!/usr/bin/env python3
"""The hostile-input campaign of issue 20: mutated MCAP logs through every vpd command that reads one.

Each input is an intact log (the sample log, the MCAP fixtures, and `../shared/external`'s MCAP
files where that folder is beside the clone) cut or edited three ways:

- truncated at every STRIDE bytes (997 by default);
- bit flips at seeded random offsets;
- size fields edited: every record's length and the first u32/u64 fields of its body set to
  0, len - 1, len + 1, 2^31, 2^32 - 1, 2^63 and 2^64 - 1.

Every mutated file goes through `vpd info`, `doctor`, `recover`, `filter`, `replay --mode open`,
`export`, `label import` (and a share of them through `infer`, the slowest) under an address-space
limit (3 GiB, the issue's), a wall-clock limit, in a folder of its own. A run passes when it ends by
itself with exit 0, or with exit 1/2 and a message on stderr; when it fails it leaves no output
and no temp file; the input's bytes are unchanged; and its peak memory (GNU time's maximum RSS) is under twice
that of the same command on the intact file (or under 64 MiB, a floor below which the ratio says
nothing). Anything else -- a signal (abort, kill), exit 101 or "panicked at" (a panic), a timeout,
an allocation failure -- is a finding, printed with the command to reproduce it.

Usage: tests/hostile/campaign.py [--quick] [--jobs N] [--json OUT.json] [--keep DIR]
  VPD_BIN (the vpd binary) and VPD_ROOT come from scripts/env.sh.
"""

import argparse
import concurrent.futures as cf
import hashlib
import json
import os
import random
import resource
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(os.environ.get("VPD_ROOT", Path(__file__).resolve().parents[2]))
GIB = 1 << 30
MEM_FLOOR_KB = 64 * 1024
MAGIC = b"\x89MCAP0\r\n"
EDIT_VALUES = [0, None, None, 1 << 31, (1 << 32) - 1, 1 << 63, (1 << 64) - 1]  # None: len -+ 1


# Exit codes that end a run normally besides 0, 1 (an error, said on stderr) and 2 (usage):
# doctor reports on stdout, 3 for errors and 4 for warnings in the file; recover's 3 says that
# the output was written but something was lost.
REPORTS = {"doctor": (3, 4), "recover": (3,)}


def commands(vpd, f, work):
    """(name, argv, the output it may leave only on success, or None) for one input file."""
    return [
        ("info", [vpd, "info", f], None),
        ("doctor", [vpd, "doctor", f], None),
        ("recover", [vpd, "recover", f, "-o", work / "rec.mcap"], work / "rec.mcap"),
        ("filter", [vpd, "filter", f, "-o", work / "flt.mcap"], work / "flt.mcap"),
        ("replay", [vpd, "replay", f, "--mode", "open", "-o", work / "m.parquet"], work / "m.parquet"),
        ("export", [vpd, "export", f, "--out", work / "tables"], work / "tables"),
        ("label-import", [vpd, "label", "import", f, "--store", work / "s.db", "--from", "ground-truth"],
         work / "s.db"),
        ("infer", [vpd, "infer", f, "-o", work / "inf.mcap"], work / "inf.mcap"),
    ]


def mcap_records(data):
    """(offset of the opcode, body length) of each record that parses from the start."""
    out = []
    pos = len(MAGIC)
    while pos + 9 <= len(data):
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        if pos + 9 + n > len(data):
            break
        out.append((pos, n))
        pos += 9 + n
    return out


def mutations(data, name, stride, flips, edits, rng):
    """(label, bytes) of the mutated files of one input."""
    for cut in range(0, len(data), stride):
        yield f"{name}@trunc{cut}", data[:cut]
    for _ in range(flips):
        i = rng.randrange(len(data))
        b = bytearray(data)
        b[i] ^= 1 << rng.randrange(8)
        yield f"{name}@flip{i}", bytes(b)
    recs = mcap_records(data)
    rng.shuffle(recs)
    done = 0
    for pos, n in recs:
        if done >= edits:
            break
        # The record length, then u64 and u32 fields at the body's first 40 bytes.
        fields = [(pos + 1, "<Q")]
        fields += [(pos + 9 + k, "<Q") for k in range(0, min(n, 40) - 7, 8)]
        fields += [(pos + 9 + k, "<I") for k in range(0, min(n, 40) - 3, 4)]
        at, fmt = rng.choice(fields)
        (old,) = struct.unpack_from(fmt, data, at)
        for v in EDIT_VALUES:
            v = old + rng.choice([-1, 1]) if v is None else v
            v &= (1 << (8 * struct.calcsize(fmt))) - 1
            if v == old:
                continue
            b = bytearray(data)
            struct.pack_into(fmt, b, at, v)
            yield f"{name}@edit{at}{fmt[1]}={v}", bytes(b)
        done += 1


TIME = "/usr/bin/time"  # GNU time: the child's own peak RSS, from a parent far smaller than this


def measure(argv, cwd, timeout_s, as_limit):
    """(returncode, a signal's negative number, or "timeout"; stderr's tail; peak RSS in KiB;
    seconds). The peak comes from GNU time's wait4 on the command: measured here, it would
    include this Python process, which the command's fork starts as a copy of."""

    def limits():
        resource.setrlimit(resource.RLIMIT_AS, (as_limit, as_limit))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))

    t0 = time.monotonic()
    env = dict(os.environ, RAYON_NUM_THREADS="1", NO_COLOR="1")
    rss_file = Path(cwd) / ".campaign-rss"
    with tempfile.TemporaryFile(dir=cwd) as err_f:
        p = subprocess.Popen([TIME, "-f", "%M", "-o", str(rss_file), *map(str, argv)], cwd=cwd,
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err_f,
                             preexec_fn=limits, env=env, start_new_session=True)
        try:
            p.wait(timeout=timeout_s)
            timed_out = False
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            timed_out = True
        err_f.seek(0)
        err = err_f.read()[-600:].decode("utf-8", "replace")
    lines = rss_file.read_text().splitlines() if rss_file.exists() else []
    rss_file.unlink(missing_ok=True)
    rc = p.returncode
    for line in lines:
        if line.startswith("Command terminated by signal"):
            rc = -int(line.split()[-1])
    peak = int(lines[-1]) if lines and lines[-1].isdigit() else 0
    return ("timeout" if timed_out else rc), err, peak, time.monotonic() - t0


def verdict(cname, rc, err, peak_kb, intact_kb, out, work):
    """None when the run passed, else what went wrong."""
    if rc == "timeout":
        return "hang (timeout)"
    if rc < 0:
        return f"killed by signal {signal.Signals(-rc).name}"
    if rc == 101 or "panicked at" in err:
        return "panic"
    if "memory allocation of" in err:
        return "allocation failure"
    reported = rc in REPORTS.get(cname, ())
    if rc not in (0, 1, 2) and not reported:
        return f"exit {rc}"
    if rc in (1, 2) and not err.strip():
        return f"exit {rc} with no message"
    if rc in (1, 2) and out is not None and out.exists():
        return "partial output left"
    stray = [p.name for p in work.iterdir() if p.name.startswith(".") and ".tmp" in p.name]
    if stray:
        return f"temp file left: {stray[0]}"
    if peak_kb > max(2 * intact_kb, MEM_FLOOR_KB):
        return f"peak memory {peak_kb / 1024:.0f} MiB > 2x intact ({intact_kb / 1024:.0f} MiB)"
    return None


def bounded_map(ex, fn, items, depth):
    """ex.map, in order, with at most `depth` items in flight (ex.map would take them all)."""
    pending = []
    for it in items:
        pending.append(ex.submit(fn, it))
        if len(pending) >= depth:
            yield pending.pop(0).result()
    for f in pending:
        yield f.result()


def inputs(quick):
    """(name, path, stride, flips, edits) of the intact logs."""
    sample = ROOT / "sample_logs" / "sample.mcap"
    out = [("sample", sample, 997, 40 if quick else 300, 8 if quick else 60)]
    fx = sorted((ROOT / "tests" / "fixtures" / "mcap").rglob("*.mcap"))
    ext_dir = ROOT.parent / "shared" / "external"
    ext = sorted(p for p in ext_dir.rglob("*.mcap") if p.stat().st_size < 1 << 20) if ext_dir.is_dir() else []
    for p in fx + ext[: (10 if quick else 30)]:
        if p.read_bytes()[:8] != MAGIC or p.stat().st_size < 64:
            continue
        stride = max(997, p.stat().st_size // (8 if quick else 40))
        out.append((str(p.relative_to(p.parents[1])), p, stride, 4 if quick else 20, 2 if quick else 10))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few hundred runs instead of thousands")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=20)
    ap.add_argument("--mem-limit-gib", type=float, default=3.0)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--infer-every", type=int, default=25, help="infer runs on every Nth mutation")
    ap.add_argument("--json", type=Path, help="write every finding and the totals here")
    ap.add_argument("--commands", help="comma-separated subset of: " + ",".join(
        c for c, _, _ in commands(Path("vpd"), Path("x"), Path("x"))))
    args = ap.parse_args()
    vpd = Path(os.environ.get("VPD_BIN", shutil.which("vpd") or "vpd"))
    if not vpd.exists():
        sys.exit(f"campaign: no vpd binary at {vpd} (source scripts/env.sh and build)")
    as_limit = int(args.mem_limit_gib * GIB)
    only = set(args.commands.split(",")) if args.commands else None
    rng = random.Random(args.seed)
    scratch = Path(tempfile.mkdtemp(prefix="vpd-campaign-"))
    findings, totals, runs = [], {}, 0
    t_start = time.monotonic()
    try:
        for name, path, stride, flips, edits in inputs(args.quick):
            data = path.read_bytes()
            # The intact file's peak memory per command: the 2x reference.
            intact = {}
            work = scratch / "intact"
            for cname, argv, out in commands(vpd, path, work):
                shutil.rmtree(work, ignore_errors=True)
                work.mkdir()
                rc, err, peak, _ = measure(argv, work, args.timeout * 4, as_limit)
                intact[cname] = peak
            muts = mutations(data, name, args.quick and max(stride, len(data) // 40) or stride,
                             flips, edits, rng)

            def jobs():
                # Lazily: the mutated copies of a 2.5 MB log at every 997 bytes would be gigabytes.
                for i, (label, body) in enumerate(muts):
                    counted[0] += 1
                    for cname, _, _ in commands(vpd, Path("x"), Path("x")):
                        if only and cname not in only:
                            continue
                        if cname != "infer" or i % args.infer_every == 0:
                            yield label, body, cname

            counted = [0]

            def one(job):
                label, body, cname = job
                work = Path(tempfile.mkdtemp(dir=scratch))
                f = work / "in.mcap"
                f.write_bytes(body)
                digest = hashlib.sha256(body).digest()
                argv, out = next((a, o) for c, a, o in commands(vpd, f, work) if c == cname)
                rc, err, peak, secs = measure(argv, work, args.timeout, as_limit)
                v = verdict(cname, rc, err, peak, intact[cname], out, work)
                if v is None and hashlib.sha256(f.read_bytes()).digest() != digest:
                    v = "input changed"
                shutil.rmtree(work, ignore_errors=True)
                return label, cname, rc, err, peak, secs, v

            with cf.ThreadPoolExecutor(args.jobs) as ex:
                for label, cname, rc, err, peak, secs, v in bounded_map(ex, one, jobs(), 4 * args.jobs):
                    runs += 1
                    t = totals.setdefault(cname, {"runs": 0, "ok0": 0, "refused": 0, "findings": 0,
                                                  "max_peak_ratio": 0.0, "max_peak_mib": 0.0})
                    t["runs"] += 1
                    t["ok0" if rc == 0 else "refused"] += 1
                    if peak and intact[cname] and peak / intact[cname] > t["max_peak_ratio"]:
                        t["max_peak_ratio"] = peak / intact[cname]
                        t["max_ratio_at"] = f"{label}: {peak / 1024:.1f} MiB, intact {intact[cname] / 1024:.1f} MiB"
                    t["max_peak_mib"] = max(t["max_peak_mib"], peak / 1024)
                    if v:
                        t["findings"] += 1
                        findings.append({"input": label, "command": cname, "verdict": v,
                                         "rc": rc, "stderr": err.strip()[-300:]})
                        print(f"FINDING {cname} {label}: {v}\n  {err.strip()[-300:]}", flush=True)
            print(f"{name}: {counted[0]} mutations, {runs} runs so far, "
                  f"{len(findings)} findings, {time.monotonic() - t_start:.0f} s", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print(f"\n{'command':<13} {'runs':>6} {'exit 0':>7} {'refused':>8} {'findings':>9} {'peak/intact':>12} "
          f"{'peak MiB':>9}  where the ratio is largest")
    for c, t in totals.items():
        print(f"{c:<13} {t['runs']:>6} {t['ok0']:>7} {t['refused']:>8} {t['findings']:>9} "
              f"{t['max_peak_ratio']:>11.2f}x {t['max_peak_mib']:>9.0f}  {t.get('max_ratio_at', '')}")
    print(f"{runs} runs, {len(findings)} findings, {time.monotonic() - t_start:.0f} s, "
          f"address space limit {args.mem_limit_gib} GiB")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "totals": totals, "findings": findings}, indent=1))
    sys.exit(1 if findings else 0)


if __name__ == "__main__":
    main()
