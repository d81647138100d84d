"""``lsctl demo``: the seed's lab work end to end on the embedded default.

Starts a simulated target and the host on loopback (separate processes), runs
:func:`host.tune.tune` through the host's REST API (identification moves, mode
measurement, the ZV⊗ZVD shaper, unshaped and shaped moves per tip load), pulls
the runs, writes a report directory and returns the table of residual vibration
per load.
"""

from __future__ import annotations

import html
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from host.http_client import HostClient
from host.stack import LocalStack, StackConfig
from host.tune import TuneConfig, TuneResult, tune

__all__ = ["run_demo", "write_demo_report"]


def run_demo(
    out_dir: Path, *, fast: bool = False, progress: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run the seed scenario; the demo table of docs/cli.md#demo.

    Parameters
    ----------
    out_dir : Path
        Report directory (``runs/``, per-load reports, ``index.html``,
        ``summary.json``; the processes' logs and run stores under ``stack/``).
    fast : bool
        Run the target on its virtual clock (as fast as the CPU allows).
    progress : callable
        Receives one line of progress text per step.

    Returns
    -------
    dict
        ``{"loads": [{"tip_mass_kg", "unshaped_vibration_m", "shaped_vibration_m",
        "reduction_pct"}...], "shaper": {...}, "report_dir", ...}``.
    """
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    clock = "virtual clock" if fast else "real time"
    progress(f"starting a simulated target and the host on loopback ({clock})")
    with LocalStack(StackConfig(data_dir=out_dir / "stack", virtual_clock=fast)) as stack:
        progress(f"host at {stack.base_url}, target on {stack.zenoh_endpoint}")
        with HostClient(stack.base_url, stack.token) as client:
            result = tune(client, TuneConfig(out_dir=out_dir), progress)
    table = result.table()
    table["elapsed_s"] = round(time.monotonic() - t0, 1)
    table["clock"] = clock
    write_demo_report(result, table, out_dir, progress)
    return table


def _fit_line(label: str, fit: dict[str, Any] | None, units: dict[str, str]) -> str:
    """One system-ID result as an HTML list item (or why there is none)."""
    if not fit:
        return ""
    if "error" in fit:
        return f"<li>{label}: failed ({html.escape(str(fit['error']))})</li>"
    truth = fit.get("truth") or {}
    params = ", ".join(
        f"{html.escape(k)} {v:.4g} {units.get(k, '')}".rstrip() + _truth_text(truth.get(k))
        for k, v in fit.get("params", {}).items()
    )
    nrmse = (fit.get("fit") or {}).get("nrmse")
    at_bounds = (fit.get("fit") or {}).get("at_bounds") or []
    extra = f"; nrmse {100 * nrmse:.2f} %" if nrmse is not None else ""
    if at_bounds:
        extra += f"; at a bound: {html.escape(', '.join(at_bounds))}"
    return f"<li>{label}: {params}{extra}</li>"


def _truth_text(row: dict[str, float] | None) -> str:
    """`` (truth X, +E %)``: the simulator's value beside an estimate, when known."""
    if not row:
        return ""
    return f" (truth {row['truth']:.4g}, {row['error_pct']:+.1f}&nbsp;%)"


def _sysid_html(result: TuneResult) -> str:
    """The preliminary (open-loop step) and the flexible-model identification."""
    pre = result.preliminary
    items = _fit_line(
        "mass&ndash;damper K_m/(M s&sup2; + b s) from the open-loop step (Table 1)",
        pre,
        {"m": "kg", "b": "N·s/m", "k_m": "N/V"},
    )
    if pre and "time_constant_s" in pre:
        items += (
            f"<li>&rarr; time constant M/b {pre['time_constant_s']:.3f} s, "
            f"{pre['speed_per_volt_m_s_v']:.3f} m/s per V (M fixed: "
            f"{html.escape(pre['mass_source'])})</li>"
        )
    sysid = result.sysid or {}
    model = sysid.get("model", "flexible")
    what = (
        "eq. (3) with Coulomb friction, c_q v|v| and the back-EMF line, jointly"
        if model == "flexible-nl"
        else "eq. (3)"
    )
    items += _fit_line(
        f"flexible model ({html.escape(str(model))}: {what}) from the unshaped ramps "
        "(each run's tip mass known)",
        result.sysid,
        {
            "m_b": "kg", "m_t": "kg", "b_b": "N·s/m", "b_t": "N·s/m", "k_t": "N/m",
            "k_m": "N/V", "coulomb_n": "N", "stiction_n": "N",
            "viscous_quadratic_n_s2_m2": "N·s²/m²", "no_load_speed_m_s": "m/s",
        },
    )  # fmt: skip
    note = (
        "<p>(truth: the simulated stage's values, its plant file's <code>sim</code> "
        "section; the error is the estimate's, in %)</p>"
        if sysid.get("truth")
        else ""
    )
    return f"<p>System identification:</p><ul>{items}</ul>{note}" if items else ""


def _inline_figures(result: TuneResult, out_dir: Path) -> str:
    """The index's inline figures (pipelines.report.inline_figures_html): each load's
    tip deflection, shaped over unshaped aligned at the reference's arrival, and the
    seed's Figure 15 across the loads."""
    from pipelines.report import inline_figures_html

    per_load = [
        (
            out_dir / f"m_t-{load.tip_mass_kg:.3f}" / "tip_deflection.png",
            f"tip deflection at {load.tip_mass_kg:.3f} kg",
            f"Tip mass {load.tip_mass_kg:.3f} kg: tip deflection, shaped and unshaped",
        )
        for load in result.loads
    ]
    fig15 = (
        out_dir / "loads" / "tip_mass_sensitivity.png",
        "vibration versus tip mass",
        "Vibration versus tip mass, % of the unshaped baseline (the seed's Figure 15)",
    )
    return inline_figures_html([*per_load, fig15])


def write_demo_report(
    result: TuneResult, table: dict[str, Any], out_dir: Path, progress: Callable[[str], None]
) -> None:
    """Per-load vibration reports (shaped vs unshaped baseline), ``summary.json`` and
    an ``index.html`` linking them."""
    from pipelines.report import write_report

    runs = Path(out_dir) / "runs"
    rows = []
    for load in result.loads:
        sub = Path(out_dir) / f"m_t-{load.tip_mass_kg:.3f}"
        progress(f"report for tip mass {load.tip_mass_kg:.3f} kg -> {sub}")
        write_report(
            runs / f"{load.shaped_run_id}.mcap",
            baseline_path=runs / f"{load.unshaped_run_id}.mcap",
            out_dir=sub,
        )
        rows.append(
            f"<tr><td>{load.tip_mass_kg:.3f}</td><td>{load.unshaped_vibration_m * 1e3:.2f}</td>"
            f"<td>{load.shaped_vibration_m * 1e3:.2f}</td><td>{load.reduction_pct:.1f}</td>"
            f'<td><a href="{sub.name}/report.html">report</a></td></tr>'
        )
    first = result.loads[0]
    progress(f"report across tip loads (the seed's Figures 14-15) -> {Path(out_dir) / 'loads'}")
    write_report(
        runs / f"{first.shaped_run_id}.mcap",
        baseline_path=runs / f"{first.unshaped_run_id}.mcap",
        out_dir=Path(out_dir) / "loads",
        load_paths=[runs / f"{load.shaped_run_id}.mcap" for load in result.loads[1:]],
    )
    (Path(out_dir) / "summary.json").write_text(json.dumps(table, indent=2), encoding="utf-8")
    figures = _inline_figures(result, Path(out_dir))
    modes = "".join(
        f"<li>m_t {m['tip_mass_kg']:.3f} kg: f_d {m['damped_freq_hz']:.3f} Hz, "
        f"&zeta; {m['zeta']:.4f}"
        + (f" ({html.escape(str(m['regime']))} regime)" if m.get("regime") else "")
        + "</li>"
        for m in result.modes
    )
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>lsctl demo</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:4px 12px;text-align:right}}</style>
</head><body><h1>lsctl demo: input shaping on a flexible-load stage</h1>
<p>Modes ({html.escape(result.modes_source)}):</p><ul>{modes}</ul>
<p>Shaper <b>{html.escape(result.shaper["name"])}</b>: {html.escape(result.shaper_explanation)}</p>
<table><tr><th>tip mass [kg]</th><th>unshaped [mm]</th><th>shaped [mm]</th>
<th>reduction [%]</th><th></th></tr>{"".join(rows)}</table>
<p>Across tip loads, vibration as % of the unloaded unshaped baseline (the seed's
Figure 15): <a href="loads/report.html">report</a>.</p>
{figures}
{_sysid_html(result)}
<p>Clock: {html.escape(str(table.get("clock")))}; elapsed {table.get("elapsed_s")} s.</p>
</body></html>"""
    (Path(out_dir) / "index.html").write_text(page, encoding="utf-8")
