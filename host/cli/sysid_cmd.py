"""CLI commands (registered by host.cli.main): ``lsctl analyze sysid``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli


def sysid(
    runs: Annotated[
        list[Path],
        typer.Argument(help="RUN.mcap, DATA.csv or DATA.parquet; several for flexible-nl."),
    ],
    model: Annotated[str, typer.Option("--model", help="mass-damper | flexible | flexible-nl")],
    fix: Annotated[
        list[str] | None,
        typer.Option("--fix", help="Known parameter NAME=VALUE, repeatable (m_t=1.481, m=13)."),
    ] = None,
    tip_mass: Annotated[
        list[str] | None,
        typer.Option(
            "--tip-mass",
            help="A run's tip mass RUN=KG (RUN: file stem), repeatable; default the run's "
            "metadata (tip_mass_kg). flexible-nl.",
        ),
    ] = None,
    free: Annotated[
        list[Path] | None,
        typer.Option(
            "--free",
            help="Free-response run, repeatable: b_t from its base-stopped decay (flexible-nl).",
        ),
    ] = None,
    bound: Annotated[
        list[str] | None,
        typer.Option("--bound", help="Bounds NAME=LO:HI, repeatable (over --bounds)."),
    ] = None,
    bounds: Annotated[
        str,
        typer.Option("--bounds", help="default (physical, wide) | appendix (the seed's box)"),
    ] = "default",
    controller: Annotated[
        Path | None,
        typer.Option("--controller", help="Controller YAML when the run's metadata names none."),
    ] = None,
    t_max_s: Annotated[
        float | None, typer.Option("--t-max-s", help="Fit only the first T seconds.")
    ] = None,
    freq_constraint_hz: Annotated[
        float | None,
        typer.Option("--freq-constraint-hz", help="Measured damped frequency [Hz] to impose."),
    ] = None,
    constraint_on: Annotated[
        str, typer.Option("--constraint-on", help="plant (as the appendix) | closed-loop")
    ] = "plant",
    out: Annotated[
        Path | None, typer.Option("--out", help="Write the identified plant YAML here.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")] = False,
) -> None:
    """Identify the mass–damper (open-loop step), the flexible model (closed-loop ramp) or
    the gray-box flexible-nl model (ramps at known tip masses, jointly)."""

    def go() -> None:
        from common.errors import ValidationError
        from common.schemas import dump_yaml
        from pipelines.sysid.bounds import BOUND_PRESETS, parse_bounds
        from pipelines.sysid.runs import (
            MODELS,
            identify_run,
            identify_runs,
            parse_fix,
            parse_tip_masses,
        )

        if model not in MODELS:
            raise ValidationError(
                f"--model {model!r} must be one of {', '.join(MODELS)}", field="model"
            )
        if constraint_on not in ("plant", "closed-loop"):
            raise ValidationError(
                f"--constraint-on {constraint_on!r} must be 'plant' or 'closed-loop'",
                field="constraint_on",
            )
        if bounds not in BOUND_PRESETS:
            raise ValidationError(
                f"--bounds {bounds!r} must be one of {', '.join(BOUND_PRESETS)}", field="bounds"
            )
        user_bounds = parse_bounds(bound)
        if model == "mass-damper" and (user_bounds or bounds != "default"):
            raise ValidationError("--bound/--bounds are for the flexible models", field="bounds")
        if model == "flexible-nl":
            if freq_constraint_hz is not None:
                raise ValidationError(
                    "--freq-constraint-hz is for --model flexible", field="freq_constraint_hz"
                )
            result, info = identify_runs(
                runs, model, tip_mass_kg=parse_tip_masses(tip_mass), free=free or (),
                fix=parse_fix(fix), bounds=user_bounds, bounds_preset=bounds,
                controller_path=controller, t_max_s=t_max_s,
            )  # fmt: skip
        else:
            if len(runs) != 1:
                raise ValidationError(
                    f"--model {model} fits one run; {len(runs)} given (flexible-nl fits several)",
                    field="runs",
                )
            if tip_mass or free:
                raise ValidationError(
                    "--tip-mass/--free are for --model flexible-nl (flexible: --fix m_t=KG)",
                    field="model",
                )
            result, info = identify_run(
                runs[0], model, fix=parse_fix(fix), controller_path=controller,  # type: ignore[arg-type]
                t_max_s=t_max_s, freq_constraint_hz=freq_constraint_hz,
                constraint_on=constraint_on, bounds=user_bounds, bounds_preset=bounds,  # type: ignore[arg-type]
            )  # fmt: skip
        if out is not None:
            out.write_text(dump_yaml(result.plant_file(name=_plant_name(runs[0]))))
        data = result.as_dict()
        data["controller_source"] = info["controller_source"]
        if info.get("free"):
            data["free_responses"] = info["free"]
        if out is not None:
            data["plant_file"] = str(out)
        for hit in data["fit"].get("at_bounds") or []:
            typer.echo(f"warning: {hit} (widen it with --bound NAME=LO:HI)", err=True)
        if as_json:
            echo_json(data)
        else:
            _print_table(data)

    run_cli(go)


def _plant_name(run: Path) -> str:
    import re

    stem = re.sub(r"[^A-Za-z0-9_.-]", "-", run.stem)[:50].lstrip("-_.") or "run"
    return f"{stem}-id"


def _print_table(data: dict) -> None:
    fit = data["fit"]
    typer.echo(f"model {data['model']}  (controller: {data['controller_source']})")
    typer.echo(
        f"fit   NRMSE {fit['nrmse']:.3g}  R² {fit['r2']:.6f}  cost {fit['cost']:.4g} m²  "
        f"rms {fit['rmse_m'] * 1e6:.1f} µm  ({fit['nfev']} simulations"
        + (f", {fit['fit_time_s']:.1f} s)" if "fit_time_s" in fit else ")")
    )
    conf = data["confidence_95"]
    if data["model"] != "flexible-nl":
        typer.echo("identifiable combinations (95 % CI):")
        for k, v in data["identifiable"].items():
            lo, hi = conf[k]
            typer.echo(f"  {k:<8} {v:12.6g}   [{lo:.6g}, {hi:.6g}]")
    sources = fit.get("sources") or {}
    hits = fit.get("bounds_hit") or {}
    if data["params"] is not None:
        typer.echo(f"physical parameters (scale: {data['scale_source']}):")
        for k, v in data["params"].items():
            ci = conf.get(k)
            extra = (
                f"   [{ci[0]:.6g}, {ci[1]:.6g}]"
                if ci
                else ("   fixed" if k in data["fixed"] else "")
            )
            if k in sources:
                extra += f"   ({sources[k]})"
            if k in hits:
                extra += f"   AT {hits[k].upper()} BOUND"
            shown = f"{v:12.6g}" if v is not None else f"{'inf':>12}"
            typer.echo(f"  {k:<26} {shown}{extra}")
    for r in data.get("per_run") or []:
        typer.echo(
            f"run {r['run_id']}: m_t {r['m_t']:g} kg  NRMSE {r['nrmse']:.3g}  initial tip "
            f"{r['tip_deflection_m'] * 1e3:+.3f} mm, {r['tip_velocity_m_s'] * 1e3:+.2f} mm/s"
        )
    if data["modes"]:
        typer.echo("closed-loop modes:  f_n [Hz]   f_d [Hz]   zeta")
        for m in data["modes"]:
            typer.echo(f"{'':19}{m['freq_hz']:8.4f}  {m['damped_freq_hz']:8.4f}  {m['zeta']:.4f}")
    for note in data["notes"]:
        typer.echo(f"note: {note}")
    if "plant_file" in data:
        typer.echo(f"plant file: {data['plant_file']}")


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app (on ``analyze_cmd.analyze_app``)."""
    from host.cli.analyze_cmd import analyze_app

    analyze_app.command("sysid")(sysid)
