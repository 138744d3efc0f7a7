"""Shared fixtures: the vpd binary (built by scripts/test) and the external test material."""
import os
import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXTERNAL = ROOT.parent / "shared" / "external"


def vpd_bin() -> str:
    b = os.environ.get("VPD_BIN") or shutil.which("vpd")
    if not b or not os.path.exists(b):
        pytest.fail("VPD_BIN is not set to a built vpd binary (run scripts/test, which builds it)")
    return b


@pytest.fixture(scope="session")
def vpd():
    exe = vpd_bin()

    def run(*args, check=True):
        p = subprocess.run([exe, *map(str, args)], capture_output=True, text=True)
        if check and p.returncode != 0:
            raise AssertionError(f"vpd {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stderr}")
        return p

    return run


@pytest.fixture(scope="session")
def external():
    return EXTERNAL


@pytest.fixture(scope="session")
def root():
    return ROOT
