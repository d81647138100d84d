"""The wheel: it builds, installs into a clean venv, and the demo runs from it.

``python -m build --wheel`` makes the wheel into a temporary directory; a new
venv gets it with ``pip install --no-deps`` (no second download of numpy,
scipy, zenoh ...: a ``.pth`` line puts the project venv's site-packages after
the new venv's own, so the dependencies resolve there while ``lsctl`` itself
can only come from the wheel; that directory's ``.pth`` files, the editable
install's hook among them, are not processed). Run from a directory outside
the source tree, ``lsctl --version`` must print the project's version and
``lsctl demo --fast --json`` must finish the seed scenario: so nothing the
demo needs at run time (plant, controller, shaper defaults, the host's static
page) may live only in ``examples/`` or elsewhere outside the packages.

The build is isolated (setuptools from the package index, as any user's
``python -m build``); without network the test is skipped, saying so. The wheel, the
venv and the demo run are session fixtures of tests/_wheel.py: tests/host/test_demo.py
asserts the figures of the same demo run.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from common import __version__
from tests._wheel import clean_env

#: the wheel, its venv and the demo (tests/_wheel.py) are set up inside the first test
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

REPO = Path(__file__).resolve().parents[1]


def test_wheel_holds_the_packages_and_data(wheel: Path):
    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in ("common", "target", "host", "pipelines"):
        assert f"{pkg}/__init__.py" in names
    assert "host/static/index.html" in names  # the live page
    assert not any(n.startswith(("tests/", "bench/", "examples/")) for n in names)
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "lsctl = host.cli.main:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_installed_lsctl_runs_from_the_wheel(wheel_venv: Path, tmp_path: Path):
    venv = wheel_venv
    lsctl = venv / "bin" / "lsctl"
    proc = subprocess.run(
        [str(lsctl), "--version"], capture_output=True, text=True, cwd=tmp_path,
        env=clean_env(), timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"lsctl {__version__}"
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c",
         "import common, host, pipelines, target; print(host.__file__, target.__file__)"],
        capture_output=True, text=True, cwd=tmp_path, env=clean_env(), check=True,
    ).stdout  # fmt: skip
    assert str(REPO) not in where and str(venv) in where


def test_demo_fast_runs_from_the_wheel(wheel_demo: tuple[dict, Path]):
    table, _out = wheel_demo  # run from the wheel's venv, outside the source tree
    assert len(table["loads"]) >= 2
    # The seed's hardware result: >= 94 % removed for every load. The sim demo is held
    # to 90 % here: this test is about the install, tests/host/test_demo.py about the result.
    for row in table["loads"]:
        assert row["reduction_pct"] > 90.0, row
    assert Path(table["report_dir"], "index.html").is_file()
