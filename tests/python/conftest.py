"""Shared fixtures: the vpd binary (built by scripts/test) and other projects' test material: the
small copies committed in tests/fixtures, and the full corpus in ../shared/external beside the clone
(CI has it, a user's clone does not; VPD_EXTERNAL points elsewhere)."""
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
EXTERNAL = pathlib.Path(os.environ.get("VPD_EXTERNAL") or ROOT.parent / "shared" / "external")
EXTERNAL_SKIP = f"external sweep skipped: {EXTERNAL} not found; checked tests/fixtures only"


def pytest_report_header(config):
    return f"external test material: {EXTERNAL}" + ("" if EXTERNAL.is_dir() else " (absent: external sweep skipped)")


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
    if not EXTERNAL.is_dir():
        pytest.skip(EXTERNAL_SKIP)
    return EXTERNAL


@pytest.fixture(scope="session", params=["fixtures", "external"])
def material(request):
    """A test taking `material` runs on tests/fixtures, then again on ../shared/external when present."""
    if request.param == "fixtures":
        return FIXTURES
    return request.getfixturevalue("external")


@pytest.fixture(scope="session")
def root():
    return ROOT


@pytest.fixture(scope="session")
def vpd_py():
    """The Python package python/vpd as installed in this venv: the wheel scripts/test builds with
    maturin (from the cargo target) and installs before the tests, so what is tested is what
    `pip install ./python/vpd` gives a user."""
    try:
        import vpd
    except ImportError as e:
        pytest.fail(f"the vpd package (python/vpd) is not installed in {sys.prefix} ({e}): scripts/test builds its wheel and installs it; by hand: pip install ./python/vpd")
    pkg = pathlib.Path(vpd.__file__).parent
    src = ROOT / "python" / "vpd" / "vpd"
    stale = [p.name for p in src.glob("*.py") if not (pkg / p.name).is_file() or (pkg / p.name).read_bytes() != p.read_bytes()]
    if stale:
        pytest.fail(f"the vpd package installed at {pkg} is not this checkout's ({', '.join(stale)} differ): reinstall it (scripts/test, or pip install ./python/vpd)")
    return vpd
