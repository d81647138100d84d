"""``lsctl design controller`` and ``lsctl design predict``: the seed's controller design step.

Thin: options become a :class:`common.design.DesignRequest`, the math is
:func:`common.design.design_controller` (the same function ``POST
/controllers/design`` calls), plots are :mod:`pipelines.design_plots`, and the
run prediction is :func:`pipelines.prediction.predict_run`. Output is a readable
table or, with ``--json``, one object: the design summary (plus ``out`` and
``plots`` when files were written).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli

__all__ = ["design_from_files", "register"]

design_app = typer.Typer(
    name="design", help="Design controllers and compare models with runs.", no_args_is_help=True
)


def _split_poles(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    out = []
    for v in values:
        out.extend(p for p in v.replace(";", ",").split(",") if p.strip())
    return out


def design_from_files(plant_text: str, request_fields: dict):
    """Design on a plant YAML: ``(DesignReport, summary dict)``.

    Parameters
    ----------
    plant_text : str
        YAML of a ``kind: plant`` document.
    request_fields : dict
        :class:`common.design.DesignRequest` fields (``None`` values dropped).
    """
    from pydantic import ValidationError as PydanticError

    from common.design import DesignRequest, design_controller
    from common.pydantic_errors import validation_error
    from common.schemas import load_document

    plant = load_document(plant_text, "plant")
    fields = {k: v for k, v in request_fields.items() if v is not None}
    try:
        req = DesignRequest(**fields)
    except PydanticError as err:
        raise validation_error(err, no_loc="request") from None
    report = design_controller(req, plant)  # type: ignore[arg-type]
    return report, report.summary()


def _fmt_pole(p: list[float]) -> str:
    z = complex(*p)
    return f"{z.real:.6f}{z.imag:+.6f}j  |z| {abs(z):.6f}"


def _print_design(summary: dict) -> None:
    c = summary["controller"]
    typer.echo(
        f"{summary['form']} controller {c['name']!r} for plant {summary['plant']['name']} "
        f"({summary['plant']['model']}) at {summary['sample_rate_hz']:g} Hz"
    )
    typer.echo(f"  num {c['num']}")
    typer.echo(f"  den {c['den']}")
    typer.echo("  " + ", ".join(f"{k} {v:.6g}" for k, v in c["params"].items()))
    cl = summary["closed_loop"]
    typer.echo(f"closed-loop poles (z-plane), stable: {cl['stable']}")
    for p in cl["poles_z"]:
        typer.echo(f"  {_fmt_pole(p)}")
    if cl["modes"]:
        typer.echo(f"{'mode':>4}  {'freq_hz':>10}  {'damped_freq_hz':>14}  {'zeta':>8}")
        for i, m in enumerate(cl["modes"]):
            typer.echo(
                f"{i:>4}  {m['freq_hz']:10.5f}  {m['damped_freq_hz']:14.5f}  {m['zeta']:8.5f}"
            )
    d = cl["dominant"]
    if d:
        typer.echo(f"dominant pair: f_n {d['freq_hz']:.5f} Hz, zeta {d['zeta']:.5f}")
    m = summary["margins"]

    def show(x, unit=""):
        return "inf" if x is None else f"{x:.4g}{unit}"

    gain = f"{show(m['gain_margin_db'], ' dB')} at {show(m['phase_crossover_hz'], ' Hz')}"
    phase = f"{show(m['phase_margin_deg'], ' deg')} at {show(m['gain_crossover_hz'], ' Hz')}"
    typer.echo(f"margins: gain {gain}, phase {phase}, min |1+L| {show(m['stability_margin'])}")
    mv = summary["move"]
    line = (
        f"move {mv['profile']} {mv['distance_m']:g} m at {mv['velocity_m_s']:g} m/s: peak "
        f"{mv['peak_u_v']:.3f} V at {mv['peak_u_time_s']:.3f} s (limit {mv['output_limit_v']:g} V)"
    )
    typer.echo(line)
    if mv["saturates"]:
        typer.echo("warning: the amplifier would saturate on this move; choose slower poles")


@design_app.command("controller")
def controller_cmd(
    plant: Annotated[
        Path, typer.Option("--plant", exists=True, dir_okay=False, help="Plant YAML.")
    ],
    poles: Annotated[
        list[str] | None,
        typer.Option(
            "--poles",
            help="Closed-loop poles to place, e.g. 0.9945+0.0172j (a pair by one member; "
            "repeat or separate by commas). Plane: --plane.",
        ),
    ] = None,
    wn: float | None = typer.Option(
        None, "--wn", help="Natural frequency f_n of the dominant pair [Hz]."
    ),
    zeta: float | None = typer.Option(None, "--zeta", help="Damping ratio of the dominant pair."),
    form: str = typer.Option("pd", "--form", help="pd | lead | pid."),
    plane: str = typer.Option("z", "--plane", help="Plane of --poles: z, or s [1/s]."),
    sample_rate: float = typer.Option(1000.0, "--sample-rate", help="Loop rate [Hz]."),
    lead_pole_hz: float | None = typer.Option(
        None, "--lead-pole-hz", help="lead: the compensator's pole [Hz] (default 10 f_n)."
    ),
    real_pole_hz: float | None = typer.Option(
        None, "--real-pole-hz", help="pid: the extra real closed-loop pole [Hz] (default 5 ζ f_n)."
    ),
    move_m: float = typer.Option(1.0, "--move-m", help="Move distance for the peak voltage [m]."),
    velocity: float = typer.Option(1.0, "--velocity", help="Move velocity [m/s]."),
    profile: str = typer.Option("ramp", "--profile", help="ramp | trapezoid | scurve."),
    output_limit: float = typer.Option(10.0, "--output-limit", help="Saturation [V]."),
    name: str | None = typer.Option(None, "--name", help="Controller name (default FORM-PLANT)."),
    out: Annotated[
        Path | None, typer.Option("--out", help="Write the controller YAML here.")
    ] = None,
    plots: Annotated[
        Path | None, typer.Option("--plots", help="Write PNG plots into this directory.")
    ] = None,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Place the dominant closed-loop poles; report poles, modes, margins, peak voltage."""

    def go() -> None:
        from common.schemas import dump_yaml

        report, summary = design_from_files(
            plant.read_text(),
            {
                "form": form,
                "poles": _split_poles(poles),
                "plane": plane,
                "freq_hz": wn,
                "zeta": zeta,
                "sample_rate_hz": sample_rate,
                "lead_pole_hz": lead_pole_hz,
                "real_pole_hz": real_pole_hz,
                "move_m": move_m,
                "velocity_m_s": velocity,
                "profile": profile,
                "output_limit_v": output_limit,
                "name": name,
            },
        )
        extra: dict = {}
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(dump_yaml(report.controller_file))
            extra["out"] = str(out)
        if plots is not None:
            from pipelines.design_plots import write_design_plots

            extra["plots"] = write_design_plots(report, plots)
        if as_json:
            echo_json({**summary, **extra})
            return
        _print_design(summary)
        if out is not None:
            typer.echo(f"wrote {out} (deploy with: lsctl deploy {out})")
        for key, path in extra.get("plots", {}).items():
            typer.echo(f"plot {key}: {path}")

    run_cli(go)


@design_app.command("locus")
def locus_cmd(
    plant: Annotated[
        Path, typer.Option("--plant", exists=True, dir_okay=False, help="Plant YAML.")
    ],
    controller: Annotated[
        Path, typer.Option("--controller", exists=True, dir_okay=False, help="Controller YAML.")
    ],
    out: Annotated[Path, typer.Option("--out", help="PNG to write.")] = Path("root_locus.png"),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """z-plane root locus of a controller's shape, its closed-loop poles '+' (Figure 5)."""

    def go() -> None:
        import math

        import numpy as np

        from common.controllers import DiscreteTF
        from common.models import params_from_plant
        from common.schemas import load_document
        from pipelines.design_plots import plot_controller_locus

        params = params_from_plant(load_document(plant.read_text(), "plant"))  # type: ignore[arg-type]
        tf = DiscreteTF.from_file(load_document(controller.read_text(), "controller"))  # type: ignore[arg-type]
        out.parent.mkdir(parents=True, exist_ok=True)
        path, locus, chosen = plot_controller_locus(params, tf, out)
        lo, hi = locus.stable_gain_range()
        data = locus.as_dict()
        summary = {
            "gain": float(np.trim_zeros(np.array(tf.num), "f")[0]),
            "closed_loop_poles_z": [[float(p.real), float(p.imag)] for p in chosen],
            "open_loop_poles_z": data["open_loop_poles_z"],
            "open_loop_zeros_z": data["open_loop_zeros_z"],
            "stable_gain_range": None if math.isnan(lo) else [lo, hi],
            "plot": str(path),
        }
        if as_json:
            echo_json(summary)
            return
        typer.echo(f"root locus of {controller.name} on {plant.name}: {path}")
        typer.echo(f"  gain {summary['gain']:.6g}; closed-loop poles:")
        for p in chosen:
            typer.echo(f"    {p.real:.6f}{p.imag:+.6f}j  |z| {abs(p):.6f}")
        if summary["stable_gain_range"] is None:
            typer.echo("  unstable at every swept gain")
        else:
            typer.echo(f"  stable over the swept gains {lo:.4g} .. {hi:.4g}")

    run_cli(go)


@design_app.command("predict")
def predict_cmd(
    run: Annotated[Path, typer.Argument(exists=True, dir_okay=False, help="RUN.mcap (or CSV).")],
    plant: Annotated[
        Path | None,
        typer.Option("--plant", exists=True, dir_okay=False, help="Plant YAML (default: run's)."),
    ] = None,
    controller: Annotated[
        Path | None,
        typer.Option(
            "--controller", exists=True, dir_okay=False, help="Controller YAML (default: run's)."
        ),
    ] = None,
    tip_mass: float | None = typer.Option(None, "--tip-mass", help="Tip mass of the model [kg]."),
    encoder_resolution: float | None = typer.Option(
        None, "--encoder-resolution", help="Model the encoder's quantisation [m] (e.g. 1e-6)."
    ),
    out: Annotated[
        Path | None, typer.Option("--out", help="Write prediction.png/.json here.")
    ] = None,
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Overlay the model's prediction on a recorded run (Figures 5 and 7) with the error."""

    def go() -> None:
        import json

        from common.schemas import load_document
        from pipelines.prediction import plot_prediction, predict_run

        pred = predict_run(
            run,
            plant=load_document(plant.read_text(), "plant") if plant else None,  # type: ignore[arg-type]
            controller=(
                load_document(controller.read_text(), "controller")  # type: ignore[arg-type]
                if controller
                else None
            ),
            tip_mass_kg=tip_mass,
            encoder_resolution_m=encoder_resolution,
        )
        summary = pred.summary()
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            summary["plot"] = str(plot_prediction(pred, out / "prediction.png"))
            (out / "prediction.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
        if as_json:
            echo_json(summary)
            return
        typer.echo(
            f"run {pred.run_id}: plant {pred.plant_name} ({pred.sources['plant']}), controller "
            f"{pred.controller_name} ({pred.sources['controller']}), {pred.t_s.size} samples"
        )
        units = {"base_m": (1e6, "um"), "u_v": (1.0, "V"), "deflection_m": (1e6, "um")}
        for key, err in pred.errors.items():
            scale, unit = units[key]
            typer.echo(
                f"  {key:<13} error rms {err['rms'] * scale:.4g} {unit}, "
                f"max {err['max'] * scale:.4g} {unit}"
            )
        for note in pred.notes:
            typer.echo(f"note: {note}")
        if "plot" in summary:
            typer.echo(f"plot: {summary['plot']}")

    run_cli(go)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(design_app, name="design")
