"""Session fixtures shared by tests/test_packaging.py and tests/host/test_demo.py: the
wheel, a clean venv it is installed in, and one ``lsctl demo --fast --json`` run.

The demo is the suite's longest run (the seed scenario: a target and a host, the tune
procedure, the analysis; ~1 min of CPU). Both modules ran it, one from the wheel and one
from the editable install, on the same source. It now runs once, from the wheel: the
packaging test asserts it works from the install, test_demo asserts its figures. Where
no wheel can be built (offline: the isolated build needs setuptools from the package
index) test_demo runs the editable install's ``lsctl`` instead, as before.

The build and the venv, from tests/test_packaging.py's docstring: ``python -m build
--wheel`` makes the wheel into a temporary directory; a new venv gets it with ``pip
install --no-deps`` (a ``.pth`` line puts the project venv's site-packages after the new
venv's own, so the dependencies resolve there while ``lsctl`` itself can only come from
the wheel). Run from a directory outside the source tree with no ``LSCTL_*`` or
``PYTHON*`` variables.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import site
import subprocess
import sys
from pathlib import Path

import pytest

__all__ = ["clean_env", "demo_run", "run_demo", "wheel", "wheel_demo", "wheel_venv"]

REPO = Path(__file__).resolve().parents[1]


def clean_env() -> dict[str, str]:
    """The environment of a user's shell: no ``LSCTL_*``, ``PYTHON*`` or user site."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LSCTL_", "PYTHON"))}
    env["PYTHONNOUSERSITE"] = "1"
    return env


@pytest.fixture(scope="session")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("build", reason="the 'build' package is not installed (dev extra)")
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(out), str(REPO)],
        capture_output=True,
        text=True,
        timeout=600,
        env=clean_env(),
    )
    if proc.returncode != 0:
        text = proc.stdout + proc.stderr
        if "Could not find a version" in text or "NewConnectionError" in text:
            pytest.skip("isolated build needs setuptools from the package index (offline)")
        raise AssertionError(f"wheel build failed:\n{text[-3000:]}")
    wheels = list(out.glob("lsctl-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="session")
def wheel_venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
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
        check=True, timeout=300, env=clean_env(),
    )  # fmt: skip
    return root


#: Wall-clock bound of one demo run [s]: ~1.5 min on the idle 2-core VM, 10 min seen
#: with the machine's load at 20 (other work beside the suite).
DEMO_TIMEOUT_S = 1200.0


def run_demo(lsctl: Path, out: Path, cwd: Path, env: dict[str, str] | None) -> dict:
    """``lsctl demo --fast --json --out out``; its JSON table (AssertionError if it failed).

    The demo runs in a session of its own; past :data:`DEMO_TIMEOUT_S` the whole
    session is killed (the demo's target and host too, not only ``lsctl``).
    """
    proc = subprocess.Popen(
        [str(lsctl), "demo", "--fast", "--json", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=env,
        start_new_session=True,
    )  # fmt: skip
    try:
        stdout, stderr = proc.communicate(timeout=DEMO_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        raise AssertionError(
            f"demo not done within {DEMO_TIMEOUT_S:g} s: {stderr[-4000:]}"
        ) from None
    assert proc.returncode == 0, stderr[-4000:]
    return json.loads(stdout)


@pytest.fixture(scope="session")
def wheel_demo(wheel_venv: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    """``(table, out)`` of ``lsctl demo --fast --json`` run from the wheel's venv, in a
    directory outside the source tree, with a user's environment."""
    work = tmp_path_factory.mktemp("wheel-demo")
    out = work / "d"
    return run_demo(wheel_venv / "bin" / "lsctl", out, work, clean_env()), out


@pytest.fixture(scope="session")
def demo_run(request: pytest.FixtureRequest, tmp_path_factory) -> tuple[dict, Path]:
    """The wheel's demo run; the editable install's where no wheel can be built."""
    try:
        return request.getfixturevalue("wheel_demo")
    except pytest.skip.Exception:
        out = tmp_path_factory.mktemp("demo")
        lsctl = Path(sys.executable).with_name("lsctl")
        return run_demo(lsctl, out, REPO, None), out
