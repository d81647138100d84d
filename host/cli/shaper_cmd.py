"""``lsctl shaper design`` and ``lsctl shaper show``: input shapers from the command line.

Thin: options become a :class:`~common.schemas.ShaperFile`, the math is
:mod:`common.shapers`; output is a readable table or, with ``--json``, exactly
``{"impulses": [{"time_s", "amplitude"}...], "duration_s"}``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli

__all__ = ["register"]

shaper_app = typer.Typer(
    name="shaper", help="Design and inspect input shapers.", no_args_is_help=True
)


def _mode_dict(method, freq, damped_freq, zeta, v_tol, band) -> dict:
    mode: dict = {"method": method, "zeta": zeta}
    if freq is not None:
        mode["freq_hz"] = freq
    if damped_freq is not None:
        mode["damped_freq_hz"] = damped_freq
    if v_tol is not None:
        mode["v_tol"] = v_tol
    if band is not None:
        mode["band_hz"] = list(band)
    return mode


def _print_table(shaper, seq, sample_rate_hz: float) -> None:
    from common.shapers import discretize_shaper, shaper_summary

    typer.echo(f"shaper {shaper.name}: {' * '.join(m.method for m in shaper.modes)}")
    typer.echo(f"{'#':>3}  {'time_s':>12}  {'amplitude':>12}")
    for i, (t, a) in enumerate(zip(seq.times_s, seq.amplitudes, strict=True)):
        typer.echo(f"{i:>3}  {t:12.6f}  {a:12.6f}")
    typer.echo(f"duration_s: {seq.duration_s:.6f}")
    for i, mode in enumerate(shaper_summary(shaper)["modes"]):
        if mode["freq_hz"] is None:
            typer.echo(f"mode {i} ({mode['method']}): no frequency given")
            continue
        typer.echo(
            f"mode {i} ({mode['method']}, f_n {mode['freq_hz']:.4f} Hz, zeta {mode['zeta']:g}): "
            f"V at mode {100 * mode['v_at_mode']:.4g} %, insensitivity at V 5 %: "
            f"{mode['insensitivity_5pct']:.4f}"
        )
    taps = discretize_shaper(shaper, sample_rate_hz)
    typer.echo(
        f"at {sample_rate_hz:g} Hz ({shaper.discretization}): {taps.n_taps} taps, "
        f"{taps.length} samples of delay line"
    )


def _plot(shaper, path: Path) -> None:
    """The sensitivity curves of :func:`common.shapers.shaper_summary`, drawn by
    :func:`pipelines.plots.plot_frequency_sensitivity`."""
    from common.shapers import shaper_summary
    from pipelines.plots import plot_frequency_sensitivity

    summary = shaper_summary(shaper, n_points=801)
    sens = summary["sensitivity"]
    plot_frequency_sensitivity(
        {
            "freq_hz": sens["freq_hz"],
            "curves": [
                {"zeta": c["zeta"], "v_pct": [100 * v for v in c["v"]]} for c in sens["curves"]
            ],
            "modes": [m for m in summary["modes"] if m["freq_hz"] is not None],
            "duration_s": summary["duration_s"],
        },
        path,
    )


@shaper_app.command("design")
def design(
    method: str = typer.Option(..., "--method", help="zv, zvd, zvdd, mzv, ei, 2hump-ei, ..."),
    freq: float | None = typer.Option(None, "--freq", help="Undamped natural frequency [Hz]."),
    damped_freq: float | None = typer.Option(
        None, "--damped-freq", help="Damped natural frequency [Hz] (a period measurement)."
    ),
    zeta: float = typer.Option(..., "--zeta", help="Damping ratio [-]."),
    v_tol: float | None = typer.Option(
        None, "--v-tol", help="Tolerable vibration (EI family, si) [-]."
    ),
    band: tuple[float, float] | None = typer.Option(
        None, "--band", help="Frequency band LO HI [Hz] (si)."
    ),
    sample_rate: float = typer.Option(1000.0, "--sample-rate", help="Loop rate [Hz]."),
    name: str = typer.Option("shaper", "--name", help="Name of the shaper file."),
    out: Annotated[Path | None, typer.Option("--out", help="Write a shaper YAML file.")] = None,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Design a one-mode shaper and print its impulses."""

    def go() -> None:
        from common.schemas import dump_yaml, parse_document
        from common.shapers import validate_shaper

        doc = {
            "kind": "shaper",
            "name": name,
            "modes": [_mode_dict(method, freq, damped_freq, zeta, v_tol, band)],
        }
        shaper = parse_document(doc, "shaper")
        seq = validate_shaper(shaper, sample_rate)
        if out is not None:
            out.write_text(dump_yaml(shaper))
        if as_json:
            echo_json(seq.to_dict())
        else:
            _print_table(shaper, seq, sample_rate)

    run_cli(go)


@shaper_app.command("show")
def show(
    file: Annotated[Path, typer.Argument(exists=True, dir_okay=False, help="Shaper YAML file.")],
    sample_rate: float = typer.Option(1000.0, "--sample-rate", help="Loop rate [Hz]."),
    plot: Annotated[
        Path | None, typer.Option("--plot", help="Write the sensitivity curve PNG.")
    ] = None,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Show a shaper file's impulses, residual vibration and insensitivity."""

    def go() -> None:
        from common.schemas import load_document
        from common.shapers import validate_shaper

        shaper = load_document(file.read_text(), "shaper")
        seq = validate_shaper(shaper, sample_rate)
        if plot is not None:
            _plot(shaper, plot)
        if as_json:
            echo_json(seq.to_dict())
        else:
            _print_table(shaper, seq, sample_rate)

    run_cli(go)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(shaper_app, name="shaper")
