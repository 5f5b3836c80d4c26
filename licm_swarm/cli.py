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


ModeOpt = Annotated[Optional[str], typer.Option("--mode", help="Zenoh mode: peer, client or router (env LICM_ZENOH_MODE).")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", help="Endpoint to connect to, e.g. tcp/10.0.0.1:7447 (env LICM_ZENOH_CONNECT, comma-separated).")]
ListenOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint to listen on (env LICM_ZENOH_LISTEN).")]
RunIdOpt = Annotated[Optional[str], typer.Option("--run-id", help="Key prefix licm/<run-id>/.", envvar="LICM_RUN_ID")]
WaitOpt = Annotated[float, typer.Option("--wait", help="Seconds to wait for the router / peers to come up.", envvar="LICM_WAIT")]


def _scenario_with_faults(
    shape, agents, config, set_, clock, rate, delay, jitter, loss, burst, partition, kill, freeze, restart_after, failover  # noqa: ANN001
) -> Scenario:
    from licm_swarm.supervisor.faults import cli_faults

    overrides = list(set_ or [])
    if clock is not None:
        overrides.append(f"clock.mode={json.dumps(clock)}")
    if rate is not None:
        overrides.append(f"clock.rate_hz={rate}")
    if not failover:
        overrides.append("agents.failover=false")
    scenario = load_scenario(shape, config, agents, overrides)
    try:
        extra = cli_faults(delay, jitter, loss, burst, kill or [], freeze or [], partition or [], restart_after)
    except ConfigError as exc:
        fail(str(exc))
    if not extra:
        return scenario
    from licm_swarm.config import validate as validate_scenario

    try:
        data = scenario_to_dict(scenario)
        data["faults"] = data["faults"] + extra
        return validate_scenario(data, "fault flags")
    except ConfigError as exc:
        fail(str(exc))
        raise


def _check_run_id(run_id: str | None) -> None:
    from licm_swarm.wire import check_run_id

    if run_id is not None:
        try:
            check_run_id(run_id)
        except ValueError as exc:
            fail(str(exc))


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
    delay: Annotated[Optional[str], typer.Option("--delay", help="Delay every link by D ticks: D, D@START or D@START:END.")] = None,
    jitter: Annotated[int, typer.Option("--jitter", help="Extra uniform delay 0..J ticks (with --delay).")] = 0,
    loss: Annotated[Optional[str], typer.Option("--loss", help="Bernoulli loss on every link: P, P@START or P@START:END.")] = None,
    burst: Annotated[Optional[str], typer.Option("--burst", help="Bursty (Gilbert-Elliott) loss with mean rate P: P[@START[:END]].")] = None,
    partition: Annotated[Optional[list[str]], typer.Option("--partition", help="Cut agents off from the rest: IDS@START:END, e.g. 1,2@100:200.")] = None,
    kill: Annotated[Optional[list[str]], typer.Option("--kill", help="SIGKILL an agent process at a tick: ID@TICK or leader@TICK.")] = None,
    freeze: Annotated[Optional[list[str]], typer.Option("--freeze", help="SIGSTOP an agent, SIGCONT later: ID@TICK:SECONDSs.")] = None,
    restart_after: Annotated[Optional[int], typer.Option("--restart-after", help="Restart killed agents this many ticks later.")] = None,
    failover: Annotated[bool, typer.Option("--failover/--no-failover", help="A live agent takes over when the leader dies.")] = True,
    topology: Annotated[str, typer.Option("--topology", help="peer: gossip mesh on loopback (default); router: supervisor routes, others are clients.", envvar="LICM_TOPOLOGY")] = "peer",
    run_id: RunIdOpt = None,
    progress: Annotated[bool, typer.Option("--progress/--quiet", help="Live progress view.")] = True,
) -> None:
    """Run a scenario as real processes: one world, one OS process per agent, over Zenoh."""
    from licm_swarm.supervisor.launch import UpOptions, run_up

    if topology not in ("peer", "router"):
        fail(f"--topology {topology!r}: use peer or router")
    _check_run_id(run_id)
    scenario = _scenario_with_faults(shape, agents, config, set_, clock, rate, delay, jitter, loss, burst, partition, kill, freeze, restart_after, failover)
    code = run_up(scenario, out, UpOptions(topology=topology, plots=plots, progress=progress, run_id=run_id))
    raise typer.Exit(code)


@app.command()
def supervise(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: OutOpt = None,
    plots: PlotOpt = True,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    run_id: RunIdOpt = "default",
    wait: WaitOpt = 60.0,
    progress: Annotated[bool, typer.Option("--progress/--quiet", help="Live progress view.")] = True,
) -> None:
    """Supervise roles started elsewhere: wait for their tokens, start, watch and record the run."""
    from licm_swarm.supervisor.launch import UpOptions, run_up
    from licm_swarm.zsession import role_endpoints

    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    ep = role_endpoints(scenario.zenoh, mode or "client", connect, listen, wait)
    code = run_up(scenario, out, UpOptions(plots=plots, progress=progress, run_id=run_id, attach=ep, startup_timeout=wait))
    raise typer.Exit(code)


@app.command()
def world(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    run_id: RunIdOpt = "default",
    wait: WaitOpt = 60.0,
) -> None:
    """The world role alone (e.g. in a container); with --mode router it is also the Zenoh router."""
    from licm_swarm.proc import become_supervised_child
    from licm_swarm.world.node import World
    from licm_swarm.zsession import role_endpoints

    become_supervised_child()
    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    ep = role_endpoints(scenario.zenoh, mode, connect, listen, wait)
    raise typer.Exit(World(scenario, run_id, ep, startup_timeout=max(wait, 60.0)).run())


@app.command()
def agent(
    agent_id: Annotated[int, typer.Option("--id", help="1-based agent id.", envvar="LICM_AGENT_ID")],
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    mode: ModeOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    run_id: RunIdOpt = "default",
    wait: WaitOpt = 60.0,
    rejoin: Annotated[bool, typer.Option("--rejoin", help="Restarted after a crash: learn who is alive first.")] = False,
) -> None:
    """One agent role alone (e.g. in a container)."""
    import signal as _signal

    from licm_swarm.agent.node import AgentNode
    from licm_swarm.proc import become_supervised_child
    from licm_swarm.zsession import role_endpoints

    become_supervised_child()
    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    if not 1 <= agent_id <= scenario.n:
        fail(f"--id {agent_id}: not an agent id in 1..{scenario.n}")
    ep = role_endpoints(scenario.zenoh, mode, connect, listen, wait)
    node = AgentNode(scenario, agent_id, run_id, ep, rejoin)
    for sig in (_signal.SIGTERM, _signal.SIGINT):
        if _signal.getsignal(sig) is not _signal.SIG_IGN:
            _signal.signal(sig, lambda *_: node.stop.set())
    raise typer.Exit(node.run())


@app.command()
def router(
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
) -> None:
    """A Zenoh router (a Python session in router mode) for agents in client mode."""
    import signal as _signal
    import threading

    from licm_swarm.zsession import Endpoints, open_session

    endpoints = Endpoints(mode="router", listen=tuple(listen or ["tcp/0.0.0.0:7447"]), connect=tuple(connect or [])).with_env()
    stop = threading.Event()
    for sig in (_signal.SIGTERM, _signal.SIGINT):
        _signal.signal(sig, lambda *_: stop.set())
    try:
        with open_session(endpoints):
            typer.echo(f"licm-swarm router: listening on {', '.join(endpoints.listen)}", err=True)
            while not stop.wait(0.5):
                pass
    except Exception as exc:  # zenoh.ZError: cannot listen
        fail(f"router: {exc}", code=3)


@app.command()
def sweep(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    loss: Annotated[str, typer.Option("--loss", help="Comma-separated loss probabilities.")] = "0",
    delay: Annotated[str, typer.Option("--delay", help="Comma-separated delays in ticks.")] = "0",
    out: OutOpt = None,
    parallel: Annotated[int, typer.Option("--parallel", "-j", help="Cells run at once (default: cores).")] = 0,
) -> None:
    """Run a loss x delay grid through the emulator; write sweep.csv and heatmaps."""
    from licm_swarm.supervisor.sweep import parse_grid, run_sweep

    scenario = load_scenario(shape, config, agents, set_)
    try:
        losses, delays = parse_grid("--loss", loss, float, upper=1.0), parse_grid("--delay", delay, int)
    except ConfigError as exc:
        fail(str(exc))
    raise typer.Exit(run_sweep(scenario, losses, delays, out, parallel))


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


@app.command()
def compose(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    image: Annotated[str, typer.Option("--image", help="Image of every service (the world's service builds it).")] = "licm-swarm:latest",
    port: Annotated[int, typer.Option("--port", min=1, max=65535, help="Port of the world's Zenoh router.")] = 7447,
    run_id: Annotated[Optional[str], typer.Option("--run-id", help="Default LICM_RUN_ID in the file (default: the scenario's name).")] = None,
) -> None:
    """Print a docker-compose file for the scenario: the world as router, one service per agent, a supervisor."""
    from licm_swarm.supervisor.compose import compose_yaml

    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    typer.echo(compose_yaml(scenario, shape, agents, None if config is None else str(config), set_, image, port, run_id), nl=False)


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
