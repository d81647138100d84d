"""CLI commands (registered by host.cli.main): ``lsctl analyze ...`` and ``lsctl report``.

Thin: each command loads the run(s), calls one pipelines function and prints a
readable table or, with ``--json``, exactly one JSON object (docs/cli.md#json-output).
Heavy imports (pandas, scipy, matplotlib) happen inside the commands.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from common.strict_json import strict_json
from host.cli.common_opts import echo_json, run_cli

__all__ = ["analyze_app", "register"]

#: ``lsctl analyze``; other modules (sysid_cmd) add their commands to it.
analyze_app = typer.Typer(help="Analyse recorded runs (MCAP, CSV, Parquet).", no_args_is_help=True)

RunArg = Annotated[Path, typer.Argument(help="Run file: .mcap, .csv or .parquet.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]


def _num(value, fmt: str = ".4g") -> str:
    return "-" if value is None else format(value, fmt)


@analyze_app.command("decrement")
def decrement_cmd(
    run: RunArg,
    cutoff_hz: Annotated[
        float, typer.Option("--cutoff-hz", help="Zero-phase low-pass cut-off [Hz].")
    ] = 20.0,
    column: Annotated[
        str | None, typer.Option("--column", help="accel_v or tip_m (default: accel_v if present).")
    ] = None,
    t_start_s: Annotated[
        float | None, typer.Option("--t-start", help="Start of the free response [s].")
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Damped frequency and damping of a free response (log decrement, seed eqs. 4-5)."""

    def go() -> dict:
        from pipelines.free_response import analyze_free_response
        from pipelines.io import load_any

        df = load_any(run).samples
        return analyze_free_response(df, column=column, cutoff_hz=cutoff_hz, t_start_s=t_start_s)

    result = run_cli(go)
    if as_json:
        echo_json(strict_json(result))
        return
    typer.echo(
        f"{run.name} ({result['column']}, low-pass {cutoff_hz:g} Hz): f_d "
        f"{_num(result['damped_freq_hz'])} Hz, zeta {_num(result['zeta'])}, "
        f"log decrement {_num(result['log_decrement'])}"
    )
    typer.echo(
        f"{'cycle':>5} {'t_s':>9} {'amplitude':>11} {'period_s':>9} {'delta':>8} {'zeta':>8}"
    )
    for c in result["cycles"]:
        typer.echo(
            f"{c['index']:>5} {c['t_s']:9.4f} {c['amplitude']:11.4g} {_num(c['period_s'], '9.4f')}"
            f" {_num(c['log_decrement'], '8.4f')} {_num(c['zeta'], '8.4f')}"
        )
    typer.echo(f"regimes (split by {result['detected_by']}):")
    for r in result["regimes"]:
        fit = r.get("fit") or {}
        typer.echo(
            f"  {r['name']:<13} cycles {r['first_cycle']}-{r['last_cycle']}: f_d "
            f"{_num(r['damped_freq_hz'])} Hz, zeta {_num(r['zeta'])} (decrement); "
            f"fit f_d {_num(fit.get('damped_freq_hz'))} Hz, zeta {_num(fit.get('zeta'))}"
            f" ± {_num(fit.get('zeta_std'), '.2g')}"
        )


@analyze_app.command("freqresp")
def freqresp_cmd(
    run: RunArg,
    input_col: Annotated[str, typer.Option("--input", help="ref_m, ref_raw_m or u_v.")] = "ref_m",
    segment_s: Annotated[
        float | None, typer.Option("--segment-s", help="Welch segment length [s].")
    ] = None,
    min_coherence: Annotated[
        float, typer.Option("--min-coherence", help="Coherence a mode peak needs.")
    ] = 0.8,
    f_max_hz: Annotated[
        float, typer.Option("--f-max-hz", help="Highest frequency shown [Hz].")
    ] = 20.0,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write a Bode plot PNG.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Frequency response (H1) of a chirp run: base position and tip acceleration."""

    def go():
        from pipelines.freqresp import frequency_response, pick_modes, plot_bode
        from pipelines.io import load_any

        df = load_any(run).samples
        fr = frequency_response(
            df, input=input_col, outputs=("base_m", "accel_v", "tip_m"), segment_s=segment_s
        )
        modes = pick_modes(fr, min_coherence=min_coherence, band_hz=(0.3, f_max_hz))
        if plot is not None:
            plot_bode(fr, plot, f_max_hz=f_max_hz, min_coherence=min_coherence, modes=modes)
        return fr, modes

    fr, modes = run_cli(go)
    if as_json:
        echo_json(strict_json({**fr.to_dict(f_max_hz=f_max_hz), "modes": modes}))
        return
    typer.echo(
        f"{run.name}: H1 from {fr.input} to {', '.join(fr.h)}; "
        f"{fr.segment_s:.3g} s segments ({1 / fr.segment_s:.3g} Hz resolution)"
    )
    typer.echo(f"{'freq_hz':>8} {'damped_freq_hz':>15} {'zeta':>8} {'mag_db':>8} {'coherence':>10}")
    for m in modes:
        typer.echo(
            f"{m['freq_hz']:8.4f} {_num(m['damped_freq_hz'], '15.4f')} {_num(m['zeta'], '8.4f')}"
            f" {m['magnitude_db']:8.2f} {m['coherence']:10.3f}"
        )
    if not modes:
        typer.echo("no resonance peak with enough coherence")
    if plot is not None:
        typer.echo(f"Bode plot: {plot}")


@analyze_app.command("design-shaper")
def design_shaper_cmd(
    runs: Annotated[
        list[Path],
        typer.Argument(help="Free-response runs, reference (e.g. unloaded) first."),
    ],
    out: Annotated[Path | None, typer.Option("--out", help="Write the shaper YAML here.")] = None,
    name: Annotated[str, typer.Option("--name", help="Name of the shaper.")] = "designed",
    v_tol: Annotated[
        float, typer.Option("--v-tol", help="Tolerable residual vibration [-].")
    ] = 0.05,
    cutoff_hz: Annotated[float, typer.Option("--cutoff-hz", help="Low-pass [Hz].")] = 20.0,
    regime: Annotated[
        str,
        typer.Option(
            "--regime",
            help="Free-response decay regime to design for: first (the base still moves) "
            "or primary (most cycles).",
        ),
    ] = "first",
    as_json: JsonOpt = False,
) -> None:
    """Design a shaper from the modes measured in one or several runs (free responses;
    chirp runs give the peaks of their frequency response)."""

    def go():
        from common.schemas import dump_yaml
        from common.shapers import design_shaper
        from pipelines.design_shaper import design_shaper_from_modes
        from pipelines.free_response import modes_from_run
        from pipelines.io import load_any

        per_run = []
        for path in runs:
            loaded = load_any(path)
            per_run.append(
                modes_from_run(loaded.samples, loaded.run_id, cutoff_hz=cutoff_hz, regime=regime)
            )
        measured = [m for modes in per_run for m in modes]
        design = design_shaper_from_modes(
            per_run, name=name, v_tol=v_tol, sources=[m[0].source for m in per_run]
        )
        if out is not None:
            out.write_text(dump_yaml(design.shaper), encoding="utf-8")
        return measured, design, design_shaper(design.shaper)

    measured, design, seq = run_cli(go)
    if as_json:
        echo_json(
            strict_json(
                {
                    **seq.to_dict(),
                    "shaper": design.shaper.model_dump(mode="json", exclude_defaults=True),
                    "measured_modes": [
                        {
                            "source": m.source,
                            "freq_hz": m.freq_hz,
                            "damped_freq_hz": m.damped_freq_hz,
                            "zeta": m.zeta,
                            "freq_tol": m.freq_tol,
                        }
                        for m in measured
                    ],
                    "families": design.families,
                    "explanation": design.explanation,
                    "out": str(out) if out is not None else None,
                }
            )
        )
        return
    for m in measured:
        typer.echo(f"{m.source}: f_d {m.damped_freq_hz:.4f} Hz, zeta {m.zeta:.4f}")
    typer.echo(design.explanation)
    if out is not None:
        typer.echo(f"wrote {out} (deploy with: lsctl deploy {out})")


def report_cmd(
    run: RunArg,
    out: Annotated[Path, typer.Option("--out", help="Directory to write the report into.")],
    baseline: Annotated[
        Path | None, typer.Option("--baseline", help="Unshaped run to compare with.")
    ] = None,
    loads: Annotated[
        list[Path] | None,
        typer.Option("--load", help="Another shaped run at another tip load (repeatable)."),
    ] = None,
    mass_points: Annotated[
        int, typer.Option("--mass-points", min=2, max=500, help="Points of the tip-mass sweep.")
    ] = 50,
    as_json: JsonOpt = False,
) -> None:
    """Vibration report of a run (and an unshaped baseline): PNG plots, HTML page, JSON."""

    def go() -> dict:
        from pipelines.report import write_report

        return write_report(run, baseline, out, loads or (), n_mass_points=mass_points)

    summary = run_cli(go)
    if as_json:
        echo_json(strict_json(summary))
        return
    m = summary["run"]["metrics"]
    b = (summary["baseline"] or {}).get("metrics")
    typer.echo(f"{'metric':<34} {'run':>12} {'baseline':>12}")
    for key in (
        "residual_vibration_m",
        "residual_vibration_accel_m",
        "rise_time_s",
        "settling_time_s",
        "tip_settling_time_s",
        "peak_following_error_m",
        "overshoot_m",
    ):
        typer.echo(
            f"{key:<34} {_num(m.get(key), '12.5g')} {_num(b.get(key) if b else None, '12.5g')}"
        )
    red = summary["reduction_pct"]
    if b is not None:
        typer.echo(
            f"vibration reduction: {_num(red['residual_vibration'], '.3g')} % (ground truth), "
            f"{_num(red['residual_vibration_accel'], '.3g')} % (accelerometer)"
        )
    typer.echo(f"report: {summary['files']['html']}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(analyze_app, name="analyze")
    app.command("report")(report_cmd)
