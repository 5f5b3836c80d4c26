"""The ``licm-swarm`` command line: thin Typer commands that load a scenario and call ``run`` functions.

Every command that runs a scenario takes ``--shape`` / ``--agents`` / ``--config`` / ``--set``.
Errors a user can cause (bad configuration, bad flags) print one line and exit with code 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from licm_swarm.config import ConfigError, Scenario, scenario_to_dict

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="LICM formation control: in-process engine and a multi-process emulator over Eclipse Zenoh.",
)

ShapeOpt = Annotated[
    Optional[str],
    typer.Option("--shape", help="triangle | square | hexagon (the paper's) or polygon | line | wedge | grid.", envvar="LICM_SHAPE"),
]
AgentsOpt = Annotated[Optional[int], typer.Option("--agents", "-n", help="Number of agents for a generated shape.")]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="Scenario TOML file.", envvar="LICM_CONFIG")]
SetOpt = Annotated[
    Optional[list[str]], typer.Option("--set", help="Override a scenario value: key.path=value (repeatable).")
]
OutOpt = Annotated[Optional[Path], typer.Option("--out", help="Run directory (default runs/<timestamp>-<name>/).")]
PlotOpt = Annotated[bool, typer.Option("--plots/--no-plots", help="Write the figures at the end of the run.")]


def fail(message: str, code: int = 2) -> None:
    """Print one line to stderr and exit: the way every user error ends."""
    typer.echo(f"licm-swarm: error: {message}", err=True)
    raise typer.Exit(code)


def load_scenario(shape: str | None, config: Path | None, agents: int | None, overrides: list[str] | None) -> Scenario:
    from licm_swarm.scenarios import resolve

    try:
        return resolve(shape=shape, config=config, agents=agents, overrides=overrides or [])
    except ConfigError as exc:
        fail(str(exc))
        raise  # unreachable; for type checkers


def _summary_line(metrics: dict) -> str:
    def fmt(v: object) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    keys = ["arrived", "ticks", "final_target_distance", "formation_error_max", "min_obstacle_clearance", "min_agent_separation", "collisions", "srm_triggers"]
    return "  ".join(f"{k}={fmt(metrics.get(k))}" for k in keys)


@app.command()
def validate(
    file: Annotated[Path, typer.Argument(help="Scenario TOML file to check.")],
    set_: SetOpt = None,
) -> None:
    """Print the resolved scenario (JSON), or the one-line error."""
    scenario = load_scenario(None, file, None, set_)
    typer.echo(json.dumps(scenario_to_dict(scenario), indent=2))


@app.command()
def sim(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: OutOpt = None,
    plots: PlotOpt = True,
) -> None:
    """Run a scenario in the in-process engine (all agents vectorised in one process)."""
    from licm_swarm.supervisor.sim import run_sim

    scenario = load_scenario(shape, config, agents, set_)
    code = run_sim(scenario, out, plots)
    raise typer.Exit(code)


@app.command()
def up(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: OutOpt = None,
    plots: PlotOpt = True,
    clock: Annotated[Optional[str], typer.Option("--clock", help="lockstep (reproducible barrier) or realtime (fixed rate).")] = None,
    rate: Annotated[Optional[float], typer.Option("--rate", help="Realtime tick rate in Hz.")] = None,
    topology: Annotated[str, typer.Option("--topology", help="peer: gossip mesh on loopback (default); router: supervisor routes, others are clients.", envvar="LICM_TOPOLOGY")] = "peer",
    run_id: Annotated[Optional[str], typer.Option("--run-id", help="Key prefix licm/<run-id>/ (default random).", envvar="LICM_RUN_ID")] = None,
    progress: Annotated[bool, typer.Option("--progress/--quiet", help="Live progress view.")] = True,
) -> None:
    """Run a scenario as real processes: one world, one OS process per agent, over Zenoh."""
    from licm_swarm.supervisor.launch import UpOptions, run_up

    overrides = list(set_ or [])
    if clock is not None:
        overrides.append(f"clock.mode={json.dumps(clock)}")
    if rate is not None:
        overrides.append(f"clock.rate_hz={rate}")
    if topology not in ("peer", "router"):
        fail(f"--topology {topology!r}: use peer or router")
    scenario = load_scenario(shape, config, agents, overrides)
    try:
        from licm_swarm.wire import check_run_id

        if run_id is not None:
            check_run_id(run_id)
    except ValueError as exc:
        fail(str(exc))
    code = run_up(scenario, out, UpOptions(topology=topology, plots=plots, progress=progress, run_id=run_id))
    raise typer.Exit(code)


@app.command()
def plot(run_dir: Annotated[Path, typer.Argument(help="A run directory.")]) -> None:
    """(Re)draw the figures of a run directory."""
    from licm_swarm.supervisor import plots

    if not (run_dir / "scenario.json").exists():
        fail(f"{run_dir}: not a run directory (no scenario.json)")
    try:
        for path in plots.write_all(run_dir):
            typer.echo(str(path))
    except (OSError, ValueError, KeyError) as exc:
        fail(f"{run_dir}: cannot plot: {exc}")


def main() -> None:
    from typer.exceptions import TyperException

    try:
        code = app(standalone_mode=False)
    except TyperException as exc:  # usage errors: bad flag, bad value, missing argument
        if exc.format_message():  # empty when the help text was just printed
            typer.echo(f"licm-swarm: error: {exc.format_message()} (see --help)", err=True)
        sys.exit(exc.exit_code)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("licm-swarm: interrupted", err=True)
        sys.exit(130)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
