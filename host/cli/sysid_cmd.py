"""CLI commands (registered by host.cli.main): ``lsctl analyze sysid``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli


def sysid(
    run: Annotated[Path, typer.Argument(help="RUN.mcap, DATA.csv or DATA.parquet.")],
    model: Annotated[str, typer.Option("--model", help="mass-damper | flexible")],
    fix: Annotated[
        list[str] | None,
        typer.Option("--fix", help="Known parameter NAME=VALUE, repeatable (m_t=1.481, m=13)."),
    ] = None,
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
    """Identify the mass–damper (open-loop step) or flexible model (closed-loop ramp)."""

    def go() -> None:
        from common.errors import ValidationError
        from common.schemas import dump_yaml
        from pipelines.sysid_run import identify_run, parse_fix

        if model not in ("mass-damper", "flexible"):
            raise ValidationError(
                f"--model {model!r} must be 'mass-damper' or 'flexible'", field="model"
            )
        if constraint_on not in ("plant", "closed-loop"):
            raise ValidationError(
                f"--constraint-on {constraint_on!r} must be 'plant' or 'closed-loop'",
                field="constraint_on",
            )
        result, info = identify_run(
            run, model, fix=parse_fix(fix), controller_path=controller, t_max_s=t_max_s,  # type: ignore[arg-type]
            freq_constraint_hz=freq_constraint_hz, constraint_on=constraint_on,  # type: ignore[arg-type]
        )  # fmt: skip
        if out is not None:
            out.write_text(dump_yaml(result.plant_file(name=_plant_name(run))))
        data = result.as_dict()
        data["controller_source"] = info["controller_source"]
        if out is not None:
            data["plant_file"] = str(out)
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
        f"rms {fit['rmse_m'] * 1e6:.1f} µm  ({fit['nfev']} simulations)"
    )
    conf = data["confidence_95"]
    typer.echo("identifiable combinations (95 % CI):")
    for k, v in data["identifiable"].items():
        lo, hi = conf[k]
        typer.echo(f"  {k:<8} {v:12.6g}   [{lo:.6g}, {hi:.6g}]")
    if data["params"] is not None:
        typer.echo(f"physical parameters (scale: {data['scale_source']}):")
        for k, v in data["params"].items():
            ci = conf.get(k)
            extra = (
                f"   [{ci[0]:.6g}, {ci[1]:.6g}]"
                if ci
                else ("   fixed" if k in data["fixed"] else "")
            )
            typer.echo(f"  {k:<8} {v:12.6g}{extra}")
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
