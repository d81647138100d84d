"""CLI commands (registered by host.cli.main): ``lsctl tune``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli


def tune_cmd(
    out: Annotated[Path, typer.Option("--out", help="Report directory.")] = Path("tune-out"),
    host: Annotated[
        str | None, typer.Option("--host", envvar="LSCTL_HOST", help="Host URL.")
    ] = None,
    target: Annotated[
        str | None, typer.Option("--target", envvar="LSCTL_TARGET", help="Target id.")
    ] = None,
    load: Annotated[
        list[float] | None,
        typer.Option(
            "--load", help="Verification tip mass [kg]; repeat (default 1.481 2.019 2.599)."
        ),
    ] = None,
    mode_load: Annotated[
        list[float] | None,
        typer.Option(
            "--mode-load",
            help="Tip mass [kg] of a free response; repeat, unloaded first, loaded last "
            "(default 1.481 2.599).",
        ),
    ] = None,
    method: Annotated[
        str | None,
        typer.Option(
            "--method",
            help="auto (default: the shortest shaper predicted on the identified model to "
            "remove >= 96 % at every load; the seed's when no credible model) or seed (ZV⊗ZVD).",
        ),
    ] = None,
    move_m: Annotated[
        float, typer.Option("--move-m", help="Verification move length [m] (the seed: 1).")
    ] = 1.0,
    velocity: Annotated[
        str,
        typer.Option(
            "--velocity",
            help="Verification move velocity [m/s], or auto: 1 m/s unless that is predicted "
            "to trip, then the fastest feasible. An explicit velocity predicted to trip is "
            "refused.",
        ),
    ] = "auto",
    profile: Annotated[
        str, typer.Option("--profile", help="Verification move profile: ramp, trapezoid, scurve.")
    ] = "ramp",
    controller: Annotated[
        str,
        typer.Option(
            "--controller",
            help="keep (the seed's PD) or design (placed on the step test's model so the "
            "predicted moves stay within limits).",
        ),
    ] = "keep",
    form: Annotated[
        str, typer.Option("--form", help="Designed controller form: pd or lead.")
    ] = "pd",
    encoder_max_speed: Annotated[
        float | None,
        typer.Option(
            "--encoder-max-speed",
            help="Encoder card speed limit [m/s] (default: the plant file's, else 1.25).",
        ),
    ] = None,
    pluck: Annotated[
        float,
        typer.Option("--pluck", help="Initial tip displacement of the free responses [m]."),
    ] = 0.05,
    mode_regime: Annotated[
        str,
        typer.Option(
            "--mode-regime",
            help="Decay regime to design for: first (base still moving) or primary (most cycles).",
        ),
    ] = "first",
    step: Annotated[
        bool,
        typer.Option(
            "--step/--no-step",
            help="Begin with the open-loop voltage step and its mass-damper fit (Table 1).",
        ),
    ] = True,
    rigid_v_tol: Annotated[
        float,
        typer.Option(
            "--rigid-v-tol",
            help="Residual vibration [-] above which the rigid-body closed-loop mode "
            "gets a ZV of its own.",
        ),
    ] = 0.05,
    table3: Annotated[
        bool, typer.Option("--table3", help="Skip the free responses; use the seed's Table 3.")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """On a live target: measure modes, design and deploy a shaper, verify it per load."""
    from host.http_client import HostClient
    from host.tune import TuneConfig, tune

    def go() -> dict:
        extra: dict = {"mode_loads_kg": tuple(mode_load)} if mode_load else {}
        if load:
            extra["verify_loads_kg"] = tuple(load)
        extra.update(_velocity_fields(velocity))
        if method is not None:
            extra["method"] = method
        cfg = TuneConfig(
            **extra,
            out_dir=out,
            target=target,
            measure_modes=not table3,
            pluck_m=pluck,
            mode_regime=mode_regime,
            step_test=step,
            rigid_v_tol=rigid_v_tol,
            distance_m=move_m,
            profile=profile,
            controller_mode=controller,
            design_form=form,
            encoder_max_speed_m_s=encoder_max_speed,
        )
        with HostClient(host) as client:
            return tune(client, cfg, lambda line: typer.echo(line, err=as_json)).table()

    table = run_cli(go)
    if as_json:
        echo_json(table)
    else:
        from host.cli.demo_cmd import _print_table

        _print_table(table)


def _velocity_fields(text: str) -> dict:
    """``--velocity``: ``auto`` or a speed [m/s]."""
    from common.errors import ValidationError

    if text.strip().lower() == "auto":
        return {"velocity_auto": True}
    try:
        return {"velocity_m_s": float(text), "velocity_auto": False}
    except ValueError:
        raise ValidationError(
            f"velocity {text!r} is neither 'auto' nor a speed in m/s", field="velocity_m_s"
        ) from None


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.command("tune")(tune_cmd)
