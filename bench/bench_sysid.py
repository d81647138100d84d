"""Benchmark: flexible-model fit on 3.5 s of 1 kHz closed-loop ramp data.

Ours (``pipelines.sysid.linear.identify_flexible``: exact modal simulation + bounded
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

A second part times the gray-box ``flexible-nl`` fit (pipelines.sysid.nonlinear) against
the linear ``flexible`` fit in the same run, on the default simulated stage
(target.sim_plant.SimPlant in process, the seed's PD, the 10 V clamp): the demo's
three unshaped 1 m ramps at 1.481/2.019/2.599 kg, 4 s each. Linear: the first
ramp, m_t fixed, the clamp in the loop, default (wide) bounds. Gray-box: the same
ramp alone, and the three jointly. Wall and CPU time (the machine is shared; CPU
time is the fit's own), medians of ``--repeats``, and their ratios; the
parameters' errors against the simulator's truth.

Usage: ``python -m bench sysid`` or
``python bench/bench_sysid.py [--cap-s 60] [--repeats 5] [--nl-only] [--out FILE.json]``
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

from common.lab_defaults import (
    OUTPUT_LIMIT_V,
    SEED_PD_DEN,
    SEED_PD_NUM,
    TABLE2_PARAMS,
    UNLOADED_TIP_MASS_KG,
    VERIFY_LOADS_KG,
    seed_pd_tf,
)
from pipelines.sysid.linear import (
    APPENDIX_BOUNDS,
    FLEXIBLE_KEYS,
    appendix_x0_clipped,
    identify_flexible,
)

TS = 1e-3
# Table 2 with the weighed tip, and the seed's PD, eq. (2) (common.lab_defaults)
TRUE = {**TABLE2_PARAMS, "m_t": UNLOADED_TIP_MASS_KG}
CZ = ct.tf(list(SEED_PD_NUM), list(SEED_PD_DEN), TS)
CZ_SEED = seed_pd_tf()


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


DEMO_LOADS_KG = VERIFY_LOADS_KG


def stage_ramp(tip_mass_kg: float, dwell_s: float = 3.0):
    """(ref_m, base_m) of one unshaped 1 m ramp at 1 m/s on the default simulated stage."""
    from common.controllers import ControllerStepper
    from common.profiles import Ramp
    from target.sim_plant import SimPlant

    plant = SimPlant()
    plant.set_tip_mass(tip_mass_kg)
    plant.reset()
    ctrl = ControllerStepper(CZ_SEED, output_limit_v=OUTPUT_LIMIT_V)
    prof = Ramp(0.0, 1.0, 1.0)
    n = round((prof.duration_s + dwell_s) * 1000.0) + 1
    ref = np.array([prof.position_at(k * TS) for k in range(n)])
    base = np.empty(n)
    for k in range(n):
        base[k] = plant.base_m
        plant.step(max(-10.0, min(10.0, ctrl.step(ref[k] - plant.base_m))))
    return ref, base


def _timed(fn, repeats: int):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return out, statistics.median(walls), statistics.median(cpus)


def run_nl(repeats: int = 3) -> dict:
    """The gray-box fit against the linear one on the same data, same process."""
    from pipelines.sysid.nonlinear import NlRun, identify_flexible_nl
    from target.sim_plant import default_plant

    plant = default_plant()
    truth = {**plant.params, **plant.sim.true_params}
    runs = []
    for m in DEMO_LOADS_KG:
        ref, base = stage_ramp(m)
        runs.append(NlRun(f"ramp-{m}", ref, base, 1000.0, m, CZ_SEED, prior=dict(plant.params)))
    t = np.arange(runs[0].n) * TS
    identify_flexible_nl(runs[:1])  # numba's compile/cache load out of the timing
    lin, lw, lc = _timed(
        lambda: identify_flexible(
            t, runs[0].ref_m, runs[0].base_m, fix={"m_t": UNLOADED_TIP_MASS_KG},
            bounds_preset="default",
            clamp_v=10.0, x0=dict(plant.params),
        ),
        repeats,
    )  # fmt: skip
    nl1, w1, c1 = _timed(lambda: identify_flexible_nl(runs[:1]), repeats)
    nl3, w3, c3 = _timed(lambda: identify_flexible_nl(runs), repeats)

    def errors(params):
        return {k: 100.0 * (params[k] / truth[k] - 1.0) for k in ("m_b", "b_b", "k_t", "k_m")}

    out = {
        "linear_one_ramp": {"wall_s": lw, "cpu_s": lc, "nrmse": lin.fit["nrmse"],
                            "errors_pct": errors(lin.params), "at_bounds": lin.fit["at_bounds"]},
        "nl_one_ramp": {"wall_s": w1, "cpu_s": c1, "nrmse": nl1.fit["nrmse"],
                        "errors_pct": errors(nl1.params), "at_bounds": nl1.fit["at_bounds"]},
        "nl_three_ramps": {"wall_s": w3, "cpu_s": c3, "nrmse": nl3.fit["nrmse"],
                           "errors_pct": errors(nl3.params), "at_bounds": nl3.fit["at_bounds"]},
        "ratio_cpu_nl_one_over_linear": c1 / lc,
        "ratio_cpu_nl_three_over_linear": c3 / lc,
    }  # fmt: skip
    lines = []
    for name in ("linear_one_ramp", "nl_one_ramp", "nl_three_ramps"):
        r = out[name]
        errs = ", ".join(f"{k} {v:+.2f} %" for k, v in r["errors_pct"].items())
        lines.append(
            f"{name:16s} wall {r['wall_s']:6.2f} s cpu {r['cpu_s']:6.2f} s nrmse "
            f"{r['nrmse']:.2e} | {errs}"
            + (f" | at bounds: {r['at_bounds']}" if r["at_bounds"] else "")
        )
    lines.append(
        f"CPU ratio flexible-nl/flexible: one ramp {out['ratio_cpu_nl_one_over_linear']:.1f}x, "
        f"three ramps {out['ratio_cpu_nl_three_over_linear']:.1f}x"
    )
    out["summary"] = "\n".join(lines)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cap-s", type=float, default=60.0, help="baseline wall-time cap [s]")
    ap.add_argument("--repeats", type=int, default=5, help="repeats of our fit (median)")
    ap.add_argument("--nl-only", action="store_true", help="only the flexible-nl comparison")
    ap.add_argument("--out", type=Path, default=Path("bench/results/bench_sysid.json"))
    args = ap.parse_args()
    results = {} if args.nl_only else run(args.cap_s, args.repeats)
    results["flexible_nl"] = run_nl(max(1, min(args.repeats, 3)))
    if "summary" in results:
        print(results["summary"])
    print(results["flexible_nl"]["summary"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
