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
``python -m build``); without network the test is skipped, saying so.
"""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

from common import __version__

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LSCTL_", "PYTHON"))}
    env["PYTHONNOUSERSITE"] = "1"
    return env


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("build", reason="the 'build' package is not installed (dev extra)")
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(out), str(REPO)],
        capture_output=True,
        text=True,
        timeout=600,
        env=_clean_env(),
    )
    if proc.returncode != 0:
        text = proc.stdout + proc.stderr
        if "Could not find a version" in text or "NewConnectionError" in text:
            pytest.skip("isolated build needs setuptools from the package index (offline)")
        raise AssertionError(f"wheel build failed:\n{text[-3000:]}")
    wheels = list(out.glob("lsctl-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("venv") / "v"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    py = root / "bin" / "python"
    own_site = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    Path(own_site, "_lsctl_deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
         "--no-index", str(wheel)],
        check=True, timeout=300, env=_clean_env(),
    )  # fmt: skip
    return root


def test_wheel_holds_the_packages_and_data(wheel: Path):
    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in ("common", "target", "host", "pipelines"):
        assert f"{pkg}/__init__.py" in names
    assert "host/static/index.html" in names  # the live page
    assert not any(n.startswith(("tests/", "bench/", "examples/")) for n in names)
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "lsctl = host.cli.main:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_installed_lsctl_runs_from_the_wheel(venv: Path, tmp_path: Path):
    lsctl = venv / "bin" / "lsctl"
    proc = subprocess.run(
        [str(lsctl), "--version"], capture_output=True, text=True, cwd=tmp_path,
        env=_clean_env(), timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"lsctl {__version__}"
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c",
         "import common, host, pipelines, target; print(host.__file__, target.__file__)"],
        capture_output=True, text=True, cwd=tmp_path, env=_clean_env(), check=True,
    ).stdout  # fmt: skip
    assert str(REPO) not in where and str(venv) in where


def test_demo_fast_runs_from_the_wheel(venv: Path, tmp_path: Path):
    proc = subprocess.run(
        [str(venv / "bin" / "lsctl"), "demo", "--fast", "--json", "--out", str(tmp_path / "d")],
        capture_output=True, text=True, cwd=tmp_path, env=_clean_env(), timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads(proc.stdout)
    assert len(table["loads"]) >= 2
    # The seed's hardware result: >= 94 % removed for every load. The sim demo is held
    # to 90 % here: this test is about the install, tests/host/test_demo.py about the result.
    for row in table["loads"]:
        assert row["reduction_pct"] > 90.0, row
    assert Path(table["report_dir"], "index.html").is_file()
