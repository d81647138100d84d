"""``python -m bench [NAME...]``: run the benchmarks, write JSON results, print a summary.

Every module ``bench/bench_<name>.py`` with a ``run() -> dict`` function is a
benchmark. Its result goes to ``bench/results/bench_<name>.json`` (with the run's
environment and wall time added). A result's ``"summary"`` string, if any, is
printed; otherwise its top-level numbers are. Modules without ``run()`` are listed
as skipped. The exit status is 1 when a benchmark raised. BLAS runs single-threaded
(``OPENBLAS_NUM_THREADS=1`` unless set), as small-matrix code should.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
import traceback
from datetime import UTC, datetime
from pathlib import Path

from bench.measure import environment

# Small-matrix work is slowed 10x and more by OpenBLAS waking its worker threads on a
# shared 2-core machine; benchmarks measure single-threaded BLAS unless told otherwise.
# Set before a benchmark module imports numpy (nothing above does).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_DIR = BENCH_DIR / "results"


def discover() -> list[str]:
    """Module names ``bench_*`` in this directory, sorted."""
    return sorted(p.stem for p in BENCH_DIR.glob("bench_*.py"))


def _summary_lines(result: dict) -> list[str]:
    if isinstance(result.get("summary"), str):
        return result["summary"].splitlines()
    return [
        f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}"
        for k, v in result.items()
        if isinstance(v, int | float | bool | str)
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="benchmarks to run (bench_tick or tick); all if none")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    args = ap.parse_args(argv)
    modules = discover()
    if args.list:
        print("\n".join(modules))
        return 0
    if args.names:
        wanted = {n if n.startswith("bench_") else f"bench_{n}" for n in args.names}
        unknown = wanted - set(modules)
        if unknown:
            print(f"unknown benchmark(s): {', '.join(sorted(unknown))}", file=sys.stderr)
            return 2
        modules = [m for m in modules if m in wanted]
    RESULTS_DIR.mkdir(exist_ok=True)
    failed = []
    for name in modules:
        print(f"== {name}", flush=True)
        try:
            module = importlib.import_module(f"bench.{name}")
        except Exception:
            traceback.print_exc()
            failed.append(name)
            continue
        run = getattr(module, "run", None)
        if not callable(run):
            print("   skipped (no run() function)")
            continue
        started = datetime.now(UTC).isoformat(timespec="seconds")
        t0 = time.perf_counter()
        try:
            result = run()
        except Exception:
            traceback.print_exc()
            failed.append(name)
            continue
        elapsed = time.perf_counter() - t0
        record = {
            "name": name,
            "started_utc": started,
            "elapsed_s": elapsed,
            "environment": environment(),
            **result,
        }
        out = RESULTS_DIR / f"{name}.json"
        out.write_text(json.dumps(record, indent=2, default=float) + "\n")
        for line in _summary_lines(result):
            print(f"   {line}")
        print(f"   ({elapsed:.1f} s, {out.relative_to(BENCH_DIR.parent)})", flush=True)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
