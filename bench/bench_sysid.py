"""Benchmark: flexible-model fit on 3.5 s of 1 kHz closed-loop ramp data.

Ours (``pipelines.sysid.identify_flexible``: exact modal simulation + bounded
trust-region least squares) against a literal port of the seed appendix's
routine, run on the same data in the same process:

* ``pos_error``: ``linear_track`` (python-control ``ss`` + ``c2d``), closed loop
  ``feedback(Cz*Gz)``, ``forced_response`` (MATLAB ``lsim``), F = Σ (y − yth)²;
* ``fmincon`` → ``scipy.optimize.minimize(method="SLSQP")`` (bounds LB/UB, and
  the ``nonlcon`` equality ceq = fd − 2.5 on eig(d2c(Gz)) in the constrained
  case), options MaxIter 500, TolFun/TolX 1e-8;
* start X0 = [8 2 50 1 3400 13.365] clipped into LB/UB (the appendix's X0 lies
  outside its own bounds: m_t 2 > 1.49, b_b 50 > 45, k_t 3400 > 390).

The baseline is capped in wall time (``--cap-s``, default 60 s); when the cap
stops it, its best point so far is scored. Ours solves the same problem: all
six parameters, the same bounds and start, no parameter fixed (the appendix's
tight bound m_t ∈ [1.48, 1.49] stands in for the weighed tip mass). Both final
parameter sets are scored with the same python-control simulation, so the
costs are comparable.

Data: Table 2 with the appendix's weighed tip mass m_t = 1.481 kg (inside the
appendix's bounds), the seed's PD in the loop, 0 → 1 m in 1 s, Tf = 3.5 s,
5 µm rms encoder noise then 1 µm quantisation.

Usage: ``python -m bench sysid`` or
``python bench/bench_sysid.py [--cap-s 60] [--repeats 5] [--out FILE.json]``
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import control as ct
import numpy as np
from scipy.optimize import minimize

from pipelines.sysid import APPENDIX_BOUNDS, FLEXIBLE_KEYS, appendix_x0_clipped, identify_flexible

TS = 1e-3
TRUE = {"m_b": 12.8, "m_t": 1.481, "b_b": 45.0, "b_t": 3.2, "k_t": 333.0, "k_m": 13.0}
CZ = ct.tf([2750.0, -2612.5], [1.0, 0.0], TS)


def linear_track(X, Ts):
    """The appendix's ``linear_track``: discrete model of the track (both outputs)."""
    mb, mt, bb, bt, kt, Km = X
    A = np.array(
        [
            [0, 1, 0, 0],
            [-kt / mb, -(bt + bb) / mb, kt / mb, bt / mb],
            [0, 0, 0, 1],
            [kt / mt, bt / mt, -kt / mt, -bt / mt],
        ]
    )
    B = np.array([[0], [Km / mb], [0], [0]])
    C = np.array([[1, 0, 0, 0], [0, 0, 1, 0]])
    Gs = ct.ss(A, B, C, np.zeros((2, 1)))
    return ct.c2d(Gs, Ts)


def closed_loop(X):
    """``feedback(Cz*Gz,1,1,1)``: unity feedback from output 1 (base) to input 1."""
    Gz = linear_track(X, TS)
    return ct.feedback(Gz * ct.ss(CZ), np.array([[1.0, 0.0]]))


def pos_error(X, t, y, yd):
    """The appendix's ``pos_error``: F = Σ (y − yth)²."""
    yth = ct.forced_response(closed_loop(X), t, yd).outputs[0]
    return float(np.sum((y - yth) ** 2))


def nonlcon_ceq(X):
    """The appendix's ``nonlcon``: ceq = fd − 2.5 from eig(d2c(Gz)), e(1)."""
    Gz = linear_track(X, TS)
    e = np.log(np.linalg.eigvals(Gz.A).astype(complex)) / TS
    osc = e[e.imag > 1e-9]
    fd = float(osc.imag.max() / (2 * math.pi)) if osc.size else 0.0
    return fd - 2.5


class _CapError(Exception):
    pass


def run_baseline(t, y, yd, constrained: bool, cap_s: float) -> dict:
    """``fmincon`` ported to SLSQP, stopped after ``cap_s`` seconds."""
    lb = [APPENDIX_BOUNDS[k][0] for k in FLEXIBLE_KEYS]
    ub = [APPENDIX_BOUNDS[k][1] for k in FLEXIBLE_KEYS]
    x0 = [appendix_x0_clipped()[k] for k in FLEXIBLE_KEYS]
    best = {"F": math.inf, "x": np.array(x0), "nfev": 0}
    t0 = time.perf_counter()

    def objective(X):
        if time.perf_counter() - t0 > cap_s:
            raise _CapError
        F = pos_error(X, t, y, yd)
        best["nfev"] += 1
        feasible = not constrained or abs(nonlcon_ceq(X)) < 1e-3
        if feasible and best["F"] > F:
            best.update(F=F, x=np.array(X))
        return F

    cons = [{"type": "eq", "fun": nonlcon_ceq}] if constrained else []
    capped = False
    message = ""
    try:
        res = minimize(
            objective, x0, method="SLSQP", bounds=list(zip(lb, ub, strict=True)),
            constraints=cons, options={"maxiter": 500, "ftol": 1e-8},
        )  # fmt: skip
        message = str(res.message)
        x_final = np.array(res.x)
    except _CapError:
        capped = True
        message = f"stopped by the {cap_s:g} s cap"
        x_final = best["x"]
    wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "capped": capped,
        "message": message,
        "nfev": best["nfev"],
        "params": dict(zip(FLEXIBLE_KEYS, map(float, x_final), strict=True)),
        "cost": pos_error(x_final, t, y, yd),
        "constraint_residual_hz": nonlcon_ceq(x_final) if constrained else None,
    }


def run_ours(t, y, yd, constrained: bool, repeats: int) -> dict:
    walls = []
    res = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = identify_flexible(t, yd, y, freq_constraint_hz=2.5 if constrained else None)
        walls.append(time.perf_counter() - t0)
    assert res is not None
    x = [res.params[k] for k in FLEXIBLE_KEYS]
    return {
        "wall_s_median": statistics.median(walls),
        "wall_s": walls,
        "nfev": res.fit["nfev"],
        "params": res.params,
        "identifiable": res.identifiable,
        "cost": pos_error(x, t, y, yd),
        "cost_own_simulation": res.fit["cost"],
        "constraint_residual_hz": nonlcon_ceq(x) if constrained else None,
    }


def make_data(seed: int = 0):
    t = np.arange(round(3.5 / TS) + 1) * TS
    yd = np.clip(t, 0.0, 1.0)
    X = [TRUE[k] for k in FLEXIBLE_KEYS]
    y = ct.forced_response(closed_loop(X), t, yd).outputs[0]
    rng = np.random.default_rng(seed)
    y = np.round((y + rng.normal(0.0, 5e-6, y.size)) / 1e-6) * 1e-6
    return t, y, yd


def run(cap_s: float = 60.0, repeats: int = 5) -> dict:
    """Both cases (without and with the appendix's ``nonlcon``); ``python -m bench sysid``."""
    t, y, yd = make_data()
    results: dict = {"data": {"n_samples": int(t.size), "true_params": TRUE}, "cases": {}}
    lines = []
    for name, constrained in (("unconstrained", False), ("appendix_nonlcon_fd_2.5", True)):
        ours = run_ours(t, y, yd, constrained, repeats)
        base = run_baseline(t, y, yd, constrained, cap_s)
        case = {
            "ours": ours,
            "baseline_appendix_port": base,
            "speedup": base["wall_s"] / ours["wall_s_median"],
            "cost_ratio_ours_over_baseline": ours["cost"] / base["cost"],
        }
        results["cases"][name] = case
        lines.append(
            f"{name:24s} ours {ours['wall_s_median'] * 1e3:7.1f} ms (median of {repeats}) "
            f"cost {ours['cost']:.6e} | appendix port {base['wall_s']:6.2f} s"
            f"{f' (capped at {cap_s:g} s)' if base['capped'] else ''} cost {base['cost']:.6e} "
            f"({base['nfev']} simulations) | {case['speedup']:.0f}x faster, "
            f"cost ratio {case['cost_ratio_ours_over_baseline']:.6f}"
        )
    results["summary"] = "\n".join(lines)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cap-s", type=float, default=60.0, help="baseline wall-time cap [s]")
    ap.add_argument("--repeats", type=int, default=5, help="repeats of our fit (median)")
    ap.add_argument("--out", type=Path, default=Path("bench/results/bench_sysid.json"))
    args = ap.parse_args()
    results = run(args.cap_s, args.repeats)
    print(results["summary"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
