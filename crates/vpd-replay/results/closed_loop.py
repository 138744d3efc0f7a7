"""What the results scripts share: one closed-loop `vpd replay` run read back as its stats and
per-frame table, and the table written whole (a temporary file renamed, so an interrupted script
leaves the previous table). The binary is $VPD_BIN, else `vpd` on PATH."""
from __future__ import annotations

import json
import os
import subprocess

import polars as pl

VPD = os.environ.get("VPD_BIN", "vpd")


class ReplayFailed(Exception):
    """vpd replay exited non-zero; the message is the end of its stderr."""


def replay_closed(controller: str, track: str, speed: float, perception: str, out: str, extra=()) -> tuple[dict, pl.DataFrame]:
    """`vpd replay --mode closed` with every other setting at its default (plus `extra`): its
    `--json` stats and the per-frame metrics (the Parquet file `out` is removed once read)."""
    cmd = [VPD, "-q", "replay", "--mode", "closed", "--controller", controller, "--track", track, "--speed", str(speed),
           "--perception", perception, "-o", out, "--json", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        lines = p.stderr.strip().splitlines() or [f"exit {p.returncode}"]
        line = next((x for x in lines if "error" in x.lower()), lines[-1])
        raise ReplayFailed(line.removeprefix("error: ")[-200:])
    stats = json.loads(p.stdout)
    df = pl.read_parquet(out)
    os.unlink(out)
    return stats, df


def write_table(path: str, text: str) -> None:
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)
    print(text)
