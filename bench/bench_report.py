"""Benchmark: full vibration report of one run (``lsctl report RUN --baseline RUN``).

Two simulated 5 s runs at 1 kHz (the seed's 0 → 1 m in 1 s ramp on the Table 2
model with the seed's PD; one shaped by examples/pickplace.yaml, one unshaped),
recorded as real MCAP files by ``target.runfiles.recorder.Recorder``. Measured:
``pipelines.report.write_report`` end to end (load both runs, metrics, the
100-point tip-mass sweep of Figure 15 — the appendix's ``n=100`` — the shaper's
frequency sensitivity, four PNGs, HTML, JSON), median of repeats, and the
tip-mass sweep alone.

Baseline in the same run: a literal port of the appendix's "Vibration
Sensitivity Routine" sweep with python-control (per tip mass: ``c2d`` of eq. 3,
``feedback(Cz*Gz)``, ``forced_response`` of the shaped reference, the
``for k`` loop that finds where the reference arrives, ``max(yt(kc:end)-1)``),
100 masses, against our sweep (``pipelines.sensitivity.tip_mass_sensitivity``).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from bench.measure import ratio, summarize, time_interleaved, time_repeats
from common.lab_defaults import UNLOADED_TIP_MASS_KG
from common.models import FlexibleParams, simulate_closed_loop
from common.schemas import load_document
from pipelines.report import write_report
from pipelines.sensitivity import SEED_PD, shape_reference, tip_mass_sensitivity
from tests._runfiles import closed_loop_samples, record_run

__all__ = ["run"]

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
REPEATS = 5
N_MASSES = 100


def _samples(shaper, seed: int) -> np.ndarray:
    t = np.arange(0, 5, 1e-3)
    ref_raw = np.clip(t - 0.5, 0, 1)
    ref = shape_reference(ref_raw, shaper, 1000.0)
    sim = simulate_closed_loop(FlexibleParams(m_t=UNLOADED_TIP_MASS_KG), SEED_PD, ref)
    rng = np.random.default_rng(seed)
    return closed_loop_samples(sim, ref_raw, ref, rng=rng, accel_noise_v=0.01, t_s=t)


def _record(run_dir: Path, run_id: str, samples: np.ndarray, shaper_yaml: str) -> Path:
    meta = {
        "stage_id": "bench",
        "move_id": run_id.rsplit("-", 1)[-1],
        "tag": "bench",
        "sample_rate_hz": "1000.0",
        "software_version": "bench",
        "tip_mass_kg": str(UNLOADED_TIP_MASS_KG),
        "plant": (EXAMPLES / "table2.yaml").read_text(),
        "controller": (EXAMPLES / "seed-pd.yaml").read_text(),
        "shaper": shaper_yaml,
        "move": '{"position_m": 1.0, "profile": "ramp"}',
    }
    record_run(run_dir, run_id, samples, metadata=meta)
    return run_dir / f"{run_id}.mcap"


def _appendix_sweep(shaper, masses: np.ndarray, ref_raw: np.ndarray) -> list[float]:
    """The appendix's loop, ported literally to python-control."""
    import control

    ts = 0.001
    t = np.arange(ref_raw.size) * ts
    cz = control.tf([2750, -2750 * 0.95], [1, 0], ts)
    r = shape_reference(ref_raw, shaper, 1000.0)  # lsim(Shaper, yd, t)
    vib = []
    for mt in masses:
        mb, bb, bt, kt, km = 12.8, 45.0, 3.2, 333.0, 13.0
        a = [
            [0, 1, 0, 0],
            [-kt / mb, -(bt + bb) / mb, kt / mb, bt / mb],
            [0, 0, 0, 1],
            [kt / mt, bt / mt, -kt / mt, -bt / mt],
        ]
        gs = control.ss(a, [[0], [km / mb], [0], [0]], [[1, 0, 0, 0], [0, 0, 1, 0]], [[0], [0]])
        gz = control.c2d(gs, ts)
        sys_cl = control.feedback(control.ss(cz) * gz, np.array([[1.0, 0.0]]))
        yt = control.forced_response(sys_cl, t, r).outputs[1]
        kc = None
        for k in range(len(r) - 1):
            if r[k] < 1 and r[k + 1] == 1 and kc is None:
                kc = k
        kc = kc if kc is not None else int(np.nonzero(r >= 1 - 1e-9)[0][0])
        vib.append(float(np.max(yt[kc:] - 1)))
    return vib


def run() -> dict:
    """Record the two runs, time the report and the sweeps; see the module docstring."""
    shaper_yaml = (EXAMPLES / "pickplace.yaml").read_text()
    shaper = load_document(shaper_yaml, expected_kind="shaper")
    run_dir = Path(tempfile.mkdtemp(prefix="bench-report-"))
    try:
        shaped = _record(run_dir, "bench-20260101T000000-shaped", _samples(shaper, 1), shaper_yaml)
        unshaped = _record(run_dir, "bench-20260101T000001-unshaped", _samples(None, 2), "")
        out_dir = run_dir / "report"
        last: dict = {}

        def report() -> None:
            last.update(write_report(shaped, unshaped, out_dir, n_mass_points=N_MASSES))

        report_s = summarize(time_repeats(report, REPEATS))

        params = FlexibleParams(m_t=UNLOADED_TIP_MASS_KG)
        ref_raw = np.clip(np.arange(0, 5, 1e-3), 0, 1)
        masses = np.linspace(0.1 * UNLOADED_TIP_MASS_KG, 2.5 * UNLOADED_TIP_MASS_KG, N_MASSES)
        ours_vib: list[float] = []
        theirs_vib: list[float] = []
        times = time_interleaved(
            {
                "ours": lambda: ours_vib.__setitem__(
                    slice(None),
                    tip_mass_sensitivity(params, SEED_PD, ref_raw, shaper, tip_masses_kg=masses)[
                        "vibration_m"
                    ],
                ),
                "appendix": lambda: theirs_vib.__setitem__(
                    slice(None), _appendix_sweep(shaper, masses, ref_raw)
                ),
            },
            repeats=3,
        )
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    ours_s, theirs_s = summarize(times["ours"]), summarize(times["appendix"])
    agree = float(np.max(np.abs(np.array(ours_vib) - np.array(theirs_vib))))
    speedup = ratio(theirs_s["median"], ours_s["median"])
    return {
        "report_s": report_s,
        "report_median_s": report_s["median"],
        "report_reduction_pct": last.get("reduction_pct"),
        "sweep_masses": N_MASSES,
        "sweep_ours_s": ours_s,
        "sweep_appendix_port_s": theirs_s,
        "sweep_speedup_x": speedup,
        "sweep_max_abs_difference_m": agree,
        "summary": (
            f"full report (2 runs, {N_MASSES}-mass sweep, 4 PNG, HTML, JSON): "
            f"median {report_s['median']:.2f} s; tip-mass sweep {ours_s['median']:.2f} s vs "
            f"appendix port (python-control) {theirs_s['median']:.2f} s = {speedup:.1f}x, "
            f"results agree to {agree:.1e} m"
        ),
    }
