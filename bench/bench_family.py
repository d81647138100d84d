"""``lsctl tune`` on stages it has never seen: N stages of the family, virtual clock.

Each stage is drawn by :func:`host.stage_family.draw_stage` (seeds ``first_seed``
on): its plant file keeps Table 2 as ``params`` and its truth in ``sim:``. For each
one a fresh simulated target (on its virtual clock, that plant file) and host
start on loopback (:class:`host.stack.LocalStack`) and :func:`host.tune.tune`
runs with the stage's loads (free responses at 1 and 1.7 × the unloaded tip,
verification at 1, 1.3 and 1.7 ×) and otherwise the defaults, or
``--controller design``. Per stage:

- the reduction of the residual vibration at every load, the seed's one-sided
  metric (tune's) and the two-sided largest |tip − final| after arrival from
  the runs' ground truth;
- trips: the target's state after tune (a latched fault is a trip), and whether
  tune refused a move before starting it (with its reason);
- the verification velocity (and whether 1 m/s was replaced), the shaper's
  duration;
- the flexible-model identification's errors against the simulator's truth [%].

Printed: the fraction of stages with at least 94 % at every load, the trips.
``python -m bench family`` runs :data:`DEFAULT_STAGES` stages with the defaults;
``python -m bench.bench_family --stages 20 --controller design`` any other set
(results in ``bench/results/bench_family[_design].json``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from common.lab_defaults import OUTPUT_LIMIT_V, SEED_PD_NUM
from host.tune import DEFAULT_METHOD

__all__ = ["run", "run_stage"]

DEFAULT_STAGES = 6
START_TIMEOUT_S = 120.0
BAR_PCT = 94.0
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def _two_sided_m(path: Path) -> float:
    """Largest |tip − final| after the reference's arrival [m] (ground truth)."""
    from pipelines.io import load_run

    df, _, _ = load_run(path)
    ref, tip = df["ref_m"].to_numpy(), df["tip_m"].to_numpy()
    moving = np.flatnonzero(np.abs(np.diff(ref)) > 1e-12)
    arrived = int(moving[-1]) + 1 if moving.size else 0
    return float(np.max(np.abs(tip[arrived:] - ref[-1])))


def run_stage(
    seed: int, root: Path, *, controller: str = "keep", method: str = DEFAULT_METHOD
) -> dict[str, Any]:
    """Tune one family stage end to end; its figures (never raises for a tune error)."""
    from host.http_client import HostClient
    from host.stack import LocalStack, StackConfig
    from host.stage_family import draw_stage

    stage = draw_stage(seed)
    work = root / stage.name
    target_yaml = stage.write(work)
    token = f"family-{seed}-token"
    out: dict[str, Any] = {
        "seed": seed,
        "truth": stage.truth,
        "verify_loads_kg": list(stage.verify_loads_kg),
        "controller": controller,
        "method": method,
    }
    cfg = StackConfig(
        data_dir=work / "stack",
        virtual_clock=True,
        token=token,
        target_args=["--config", str(target_yaml)],
    )
    lines: list[str] = []
    t0 = time.perf_counter()
    stack = LocalStack(cfg).start(timeout_s=START_TIMEOUT_S)  # a loaded machine starts slowly
    try:
        with HostClient(stack.base_url, token) as client:
            result, status = _tune(client, stage, work, controller, method, lines, out)
    finally:
        stack.stop()
    out["elapsed_s"] = time.perf_counter() - t0
    fault = status.get("fault")
    out["trip"] = fault.get("code") if isinstance(fault, dict) else None
    out["log"] = lines[-40:]
    if result is None:
        return out
    table = result.table()
    runs = work / "out" / "runs"
    loads = []
    for row in result.loads:
        un = _two_sided_m(runs / f"{row.unshaped_run_id}.mcap")
        sh = _two_sided_m(runs / f"{row.shaped_run_id}.mcap")
        loads.append(
            {
                "tip_mass_kg": row.tip_mass_kg,
                "reduction_pct": row.reduction_pct,
                "unshaped_vibration_m": row.unshaped_vibration_m,
                "shaped_vibration_m": row.shaped_vibration_m,
                "two_sided_reduction_pct": 100.0 * (1.0 - sh / un) if un > 0 else math.nan,
            }
        )
    sysid = table.get("sysid") or {}
    out.update(
        {
            "outcome": "done",
            "loads": loads,
            "worst_reduction_pct": min(r["reduction_pct"] for r in loads),
            "worst_two_sided_pct": min(r["two_sided_reduction_pct"] for r in loads),
            "velocity_m_s": table["moves"].get("velocity_m_s"),
            "velocity_replaced": table["moves"].get("replaced"),
            "shaper_duration_s": table["shaper"].get("duration_s"),
            "shaper": [m.get("method") for m in table["shaper"].get("modes", [])],
            "controller_info": {
                k: table["controller"].get(k) for k in ("name", "freq_hz", "zeta", "feasible")
            },
            "sysid_model": sysid.get("model"),
            "sysid_error_pct": {k: v["error_pct"] for k, v in (sysid.get("truth") or {}).items()},
            "sysid_nrmse": (sysid.get("fit") or {}).get("nrmse"),
        }
    )
    return out


def _tune(client, stage, work: Path, controller: str, method: str, lines: list, out: dict):
    """Run tune; (result or None, the target's status after it)."""
    from common.errors import LsctlError
    from host.tune import TuneConfig, tune

    try:
        result = tune(
            client,
            TuneConfig(
                out_dir=work / "out",
                mode_loads_kg=stage.mode_loads_kg,
                verify_loads_kg=stage.verify_loads_kg,
                controller_mode=controller,
                method=method,
            ),
            lines.append,
        )
    except LsctlError as err:
        result = None
        out["outcome"] = "refused" if "not started" in err.message else "failed"
        out["reason"] = err.message
    except Exception as err:  # a bug: record it, keep benchmarking the others
        result = None
        out["outcome"] = "error"
        out["reason"] = f"{type(err).__name__}: {err}"
        out["traceback"] = traceback.format_exc()
    try:
        status = client.status()
    except LsctlError as err:  # a starved machine: the target's status lapsed
        status = {"state": "unknown", "fault": None, "status_error": err.message}
    return result, status


def baseline_trip(seed: int) -> dict[str, Any]:
    """The baseline, in process: the seed's procedure without the check, i.e. its 1 m
    ramp at 1 m/s with the seed's PD at every verification load on the simulated
    stage (``target.sim_plant.SimPlant``); the encoder speed per tick against the
    1.25 m/s that trips ``encoder_overspeed``."""
    from host.stage_family import draw_stage
    from target.sim_plant import SimPlant

    stage = draw_stage(seed)
    ref = 0.2 + np.clip(np.arange(2500) * 1e-3, 0.0, 1.0)
    peaks, tripped = [], False
    for m_t in stage.verify_loads_kg:
        plant = SimPlant(stage.plant_file())
        plant.set_tip_mass(m_t)
        plant.reset(base_m=0.2)
        e_prev, prev, peak = 0.0, plant.base_m, 0.0
        for r in ref:
            e = r - plant.base_m
            u_v = SEED_PD_NUM[0] * e + SEED_PD_NUM[1] * e_prev  # eq. (2), unsaturated
            plant.step(max(-OUTPUT_LIMIT_V, min(OUTPUT_LIMIT_V, u_v)))
            e_prev = e
            peak = max(peak, abs(plant.base_m - prev) * 1e3)
            prev = plant.base_m
            tripped = tripped or not plant.ok  # the card's over-speed (it caps the counts)
        peaks.append(peak)
    return {"peak_speed_m_s": peaks, "would_trip": tripped or max(peaks) > 1.25}


def _summary(stages: list[dict[str, Any]], controller: str) -> dict[str, Any]:
    for s in stages:
        s["baseline"] = baseline_trip(s["seed"])
    base_trips = sum(1 for s in stages if s["baseline"]["would_trip"])
    done = [s for s in stages if s.get("outcome") == "done"]
    ok = [s for s in done if s["worst_reduction_pct"] >= BAR_PCT]
    ok2 = [s for s in done if s["worst_two_sided_pct"] >= BAR_PCT]
    trips = [s for s in stages if s.get("trip")]
    refused = [s for s in stages if s.get("outcome") == "refused"]
    errors = [s for s in stages if s.get("outcome") in ("failed", "error")]
    n = len(stages)
    key_errs: dict[str, list[float]] = {}
    for s in done:
        for k, v in (s.get("sysid_error_pct") or {}).items():
            key_errs.setdefault(k, []).append(abs(v))
    lines = [
        f"{n} family stages, --controller {controller}: "
        f"{len(ok)}/{n} ({100 * len(ok) / n:.0f} %) at >= {BAR_PCT:g} % on every load "
        f"(two-sided metric: {len(ok2)}/{n}); trips {len(trips)}; refused before a move "
        f"{len(refused)}; failed {len(errors)}",
        f"  baseline (the seed's 1 m/s ramp with the seed's PD, unchecked, in process): "
        f"over the encoder's 1.25 m/s on {base_trips}/{n} stages",
    ]
    for s in stages:
        if s.get("outcome") == "done":
            red = " / ".join(f"{r['reduction_pct']:.1f}" for r in s["loads"])
            lines.append(
                f"  seed {s['seed']:3d}: {red} % (worst two-sided {s['worst_two_sided_pct']:.1f}"
                f"), {s['velocity_m_s']:.3f} m/s, shaper {1e3 * s['shaper_duration_s']:.0f} ms"
                f" {'x'.join(s['shaper'])}, trip {s['trip']}"
            )
        else:
            lines.append(f"  seed {s['seed']:3d}: {s['outcome']}: {s.get('reason', '')[:160]}")
    if key_errs:
        lines.append(
            "  |identification error| median: "
            + ", ".join(f"{k} {np.median(v):.1f} %" for k, v in sorted(key_errs.items()))
        )
    return {
        "stages_n": n,
        "at_bar_n": len(ok),
        "at_bar_fraction": len(ok) / n if n else math.nan,
        "at_bar_two_sided_n": len(ok2),
        "trips_n": len(trips),
        "baseline_would_trip_n": base_trips,
        "refused_n": len(refused),
        "failed_n": len(errors),
        "identification_abs_error_median_pct": {
            k: float(np.median(v)) for k, v in key_errs.items()
        },
        "summary": "\n".join(lines),
    }


def run(
    stages: int | None = None,
    *,
    first_seed: int = 0,
    controller: str = "keep",
    method: str = DEFAULT_METHOD,
    keep_dir: Path | None = None,
) -> dict[str, Any]:
    """Tune ``stages`` family stages (env ``BENCH_FAMILY_N``, default 6); the figures."""
    n = stages if stages is not None else int(os.environ.get("BENCH_FAMILY_N", DEFAULT_STAGES))
    with tempfile.TemporaryDirectory(prefix="bench-family-") as tmp:
        root = Path(keep_dir) if keep_dir else Path(tmp)
        results = []
        for seed in range(first_seed, first_seed + n):
            res = run_stage(seed, root, controller=controller, method=method)
            results.append(res)
            if keep_dir:  # each stage's figures as soon as it is done
                (root / f"family-{seed}" / "stage.json").write_text(
                    json.dumps(res, indent=2, default=float), encoding="utf-8"
                )
            print(
                f"   seed {seed}: {res.get('outcome')} worst "
                f"{res.get('worst_reduction_pct', float('nan')):.1f} % trip {res.get('trip')} "
                f"({res['elapsed_s']:.0f} s)",
                flush=True,
            )
    return {"controller": controller, "method": method, **_summary(results, controller),
            "stages": results}  # fmt: skip


def _suffix(args) -> str:
    suffix = "" if (args.controller, args.method) == ("keep", DEFAULT_METHOD) else (
        f"_{args.controller}" + ("" if args.method == DEFAULT_METHOD else f"_{args.method}")
    )  # fmt: skip
    return suffix + (f"_{args.tag}" if args.tag else "")


def _merge(args) -> int:
    """Stages run by several processes (``--keep-dir``), as one result."""
    from bench.measure import environment

    found = sorted(
        (json.loads(p.read_text()) for d in args.merge for p in d.glob("family-*/stage.json")),
        key=lambda r: r["seed"],
    )
    result = {"controller": args.controller, "method": args.method,
              **_summary(found, args.controller), "stages": found}  # fmt: skip
    suffix = _suffix(args)
    path = RESULTS_DIR / f"bench_family{suffix}.json"
    record = {"name": f"bench_family{suffix}", "merged_from": [str(d) for d in args.merge],
              "environment": environment(), **result}  # fmt: skip
    RESULTS_DIR.mkdir(exist_ok=True)
    path.write_text(json.dumps(record, indent=2, default=float) + "\n")
    print(result["summary"])
    print(f"({path})")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_family", description=__doc__)
    ap.add_argument("--stages", type=int, default=DEFAULT_STAGES)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--controller", choices=("keep", "design"), default="keep")
    ap.add_argument("--method", choices=("seed", "auto"), default=DEFAULT_METHOD)
    ap.add_argument("--keep-dir", type=Path, default=None, help="keep the stages' files here")
    ap.add_argument("--tag", default="", help="added to the results file's name")
    ap.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        help="instead of running: merge these keep dirs' stage.json files into one result",
    )
    args = ap.parse_args(argv)
    if args.merge:
        return _merge(args)
    from bench.measure import environment

    t0 = time.perf_counter()
    result = run(
        args.stages, first_seed=args.first_seed, controller=args.controller,
        method=args.method, keep_dir=args.keep_dir,
    )  # fmt: skip
    suffix = _suffix(args)
    RESULTS_DIR.mkdir(exist_ok=True)
    path = RESULTS_DIR / f"bench_family{suffix}.json"
    record = {"name": f"bench_family{suffix}", "elapsed_s": time.perf_counter() - t0,
              "environment": environment(), **result}  # fmt: skip
    path.write_text(json.dumps(record, indent=2, default=float) + "\n")
    print(result["summary"])
    print(f"({path})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
