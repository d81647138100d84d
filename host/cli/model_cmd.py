"""``lsctl model modes``: the modes of a plant model, open loop or closed with a controller.

Thin: the files are parsed by :mod:`common.schemas`, the math is :mod:`common.models`;
output is a readable table or, with ``--json``, exactly
``{"modes": [{"freq_hz", "damped_freq_hz", "zeta"}...]}`` ascending by frequency.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli

__all__ = ["model_modes", "register"]

model_app = typer.Typer(name="model", help="Inspect plant models.", no_args_is_help=True)


def model_modes(
    plant_text: str,
    controller_text: str | None = None,
    sample_rate_hz: float | None = None,
    tip_mass_kg: float | None = None,
):
    """Modal analysis of a plant file's model, closed with a controller file if given.

    Parameters
    ----------
    plant_text, controller_text : str
        YAML of a ``kind: plant`` and (optionally) a ``kind: controller`` document.
    sample_rate_hz : float, optional
        Loop rate [Hz]; with a controller it must equal the controller's rate (the
        default). Without one the plant's continuous model is analysed (exact; a
        ZOH model at any rate has the same modes).
    tip_mass_kg : float, optional
        Replace the flexible model's tip mass [kg].

    Returns
    -------
    (ModalAnalysis, str)
        The analysis and a one-line description of what was analysed.
    """
    from common.controllers import DiscreteTF
    from common.errors import ValidationError
    from common.models import (
        FlexibleParams,
        closed_loop,
        continuous_ss,
        modes,
        params_from_plant,
        plant_discrete,
    )
    from common.schemas import load_document

    plant = load_document(plant_text, "plant")
    params = params_from_plant(plant)
    if tip_mass_kg is not None:
        if not isinstance(params, FlexibleParams):
            raise ValidationError(
                f"--tip-mass applies to model flexible-two-mass, not {plant.model}",
                field="tip_mass_kg",
            )
        params = params.with_tip_mass(tip_mass_kg)
    if controller_text is None:
        if sample_rate_hz is not None and not (
            math.isfinite(sample_rate_hz) and sample_rate_hz > 0
        ):
            raise ValidationError(
                f"sample_rate_hz {sample_rate_hz} must be > 0", field="sample_rate_hz"
            )
        return modes(continuous_ss(params)), f"plant {plant.name} ({plant.model}), open loop"
    doc = load_document(controller_text, "controller")
    tf = DiscreteTF.from_file(doc)
    rate = tf.sample_rate_hz
    if sample_rate_hz is not None and not math.isclose(sample_rate_hz, rate, rel_tol=1e-9):
        raise ValidationError(
            f"--sample-rate {sample_rate_hz:g} does not match controller {doc.name!r} "
            f"sample_rate_hz {rate:g}",
            field="sample_rate_hz",
        )
    cl = closed_loop(plant_discrete(params, rate), tf)
    what = f"plant {plant.name} ({plant.model}) with controller {doc.name} at {rate:g} Hz"
    return modes(cl), what + f", closed loop (order {cl.order})"


def _print_table(analysis, what: str) -> None:
    typer.echo(what)
    if analysis.modes:
        typer.echo(f"{'mode':>4}  {'freq_hz':>12}  {'damped_freq_hz':>14}  {'zeta':>10}")
        for i, m in enumerate(analysis.modes):
            typer.echo(f"{i:>4}  {m.freq_hz:12.6f}  {m.damped_freq_hz:14.6f}  {m.zeta:10.6f}")
    else:
        typer.echo("no oscillatory mode")
    if analysis.real_poles_s:
        rates = ", ".join(f"{p:.6g}" for p in analysis.real_poles_s)
        typer.echo(f"real poles [1/s]: {rates}")
    unstable = [m for m in analysis.modes if m.zeta < 0] + [
        p for p in analysis.real_poles_s if p > 1e-9
    ]
    if unstable:
        typer.echo("warning: the model is unstable (negative zeta or positive real pole)")


@model_app.command("modes")
def modes_cmd(
    plant: Annotated[
        Path, typer.Option("--plant", exists=True, dir_okay=False, help="Plant YAML.")
    ],
    controller: Annotated[
        Path | None,
        typer.Option(
            "--controller", exists=True, dir_okay=False, help="Controller YAML (closed loop)."
        ),
    ] = None,
    sample_rate: float | None = typer.Option(
        None, "--sample-rate", help="Loop rate [Hz] (default: the controller's, e.g. 1000)."
    ),
    tip_mass: float | None = typer.Option(
        None, "--tip-mass", help="Tip mass in kg, replacing the plant file's m_t."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Oscillatory modes (f_n, f_d, zeta), ascending: open loop, or closed with --controller."""

    def go() -> None:
        analysis, what = model_modes(
            plant.read_text(),
            controller.read_text() if controller is not None else None,
            sample_rate,
            tip_mass,
        )
        if as_json:
            echo_json(analysis.as_dict())
        else:
            _print_table(analysis, what)

    run_cli(go)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(model_app, name="model")
