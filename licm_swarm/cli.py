"""The ``licm-swarm`` command line: thin Typer commands that load a scenario and call ``run`` functions.

Every command that runs a scenario takes ``--shape`` / ``--agents`` / ``--config`` / ``--set``.
Errors a user can cause (bad configuration, bad flags) print one line and exit with code 2.
"""

from __future__ import annotations

import json
import signal as _signal
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn, Optional

import typer

from licm_swarm.config import ConfigError, Scenario, scenario_to_dict
from licm_swarm.outcome import Interruption

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="LICM formation control: in-process engine and a multi-process emulator over Eclipse Zenoh.",
)

# --view [MODE] (licm_swarm.view): a flag that may take a value
ViewOpt = Annotated[Optional[str], typer.Option(
    "--view", metavar="[MODE]",
    help="Live view (Rerun, the optional view extra): auto (native window, else web), native, web (prints the URL), rrd (save only).")]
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
ForceOpt = Annotated[bool, typer.Option("--force", help="--out may name an earlier run's directory: its files are deleted first.")]


def fail(message: str, code: int = 2) -> NoReturn:
    """Print one line to stderr and exit: the way every user error ends."""
    typer.echo(f"licm-swarm: error: {message}", err=True)
    raise typer.Exit(code)


def load_scenario(shape: str | None, config: Path | None, agents: int | None, overrides: list[str] | None) -> Scenario:
    from licm_swarm.scenarios import resolve

    try:
        return resolve(shape=shape, config=config, agents=agents, overrides=overrides or [])
    except ConfigError as exc:
        fail(_blame_override(str(exc), overrides or []))
        raise  # unreachable; for type checkers


def _blame_override(message: str, overrides: list[str]) -> str:
    """``--shape triangle: clock.rate_hz: ...`` names the flag instead when a ``--set`` put that
    value there; a problem with a section the ``--set`` made (``foo: unknown key`` for
    ``--set foo.bar=1``) names the flag and the section."""
    if message.startswith("--set"):
        return message
    for text in reversed(overrides):
        parts = text.partition("=")[0].strip().split(".")
        for depth in range(len(parts), 0, -1):
            key = ".".join(parts[:depth])
            marker = f": {key}: "
            if key and marker in message:
                rest = message.split(marker, 1)[1]
                return f"--set {text}: {rest}" if depth == len(parts) else f"--set {text}: {key}: {rest}"
    return message


def _check_out(out: Path | None, force: bool) -> None:
    """``--out``: refuse a file, a place that cannot be created, a non-empty directory without --force."""
    from licm_swarm.supervisor.rundir import check_out

    try:
        check_out(out, force)
    except ConfigError as exc:
        fail(str(exc))


def _replace_out(out: Path | None, force: bool) -> None:
    """With --force, the old run's files go before the new run writes a single one."""
    from licm_swarm.supervisor.rundir import clear_run_dir

    if force and out is not None:
        try:
            clear_run_dir(out)
        except OSError as exc:
            fail(f"--out {out}: cannot clear the old run: {exc}")


def _check_process_faults_supported(scenario: Scenario, command: str, hint: str) -> None:
    from licm_swarm.supervisor.faults import PROCESS_KINDS, describe

    bad = [f"faults[{i}] ({describe(f)})" for i, f in enumerate(scenario.faults) if f.kind in PROCESS_KINDS]
    if bad:
        fail(f"{command} cannot carry out process faults: {', '.join(bad)}; {hint}")


def _check_faults_possible(scenario: Scenario, count: int | None = None) -> None:
    """The scenario's own ``[[faults]]`` (the first ``count``) that cannot happen: one line, exit 2."""
    from licm_swarm.supervisor.faults import describe, impossible

    for i, f in enumerate(scenario.faults[:count]):
        problem = impossible(f, scenario.n, scenario.stop.k_max)
        if problem:
            fail(f"faults[{i}] ({describe(f)}): {problem}")


@app.command()
def laws() -> None:
    """List the control laws available here, one line each (control.law = NAME; docs/laws.md)."""
    from licm_swarm.agent.laws import available

    rows = available()
    width = max(len(name) for name, _ in rows)
    for name, summary in rows:
        typer.echo(f"{name.ljust(width)}  {summary}")
    typer.echo("(or any package.module:Name whose class derives from licm_swarm.agent.laws.Law)")


def _warn(scenario: Scenario) -> None:
    """Before a run: a target that can never be reached is one line and exit 2; what works against the
    run - its placement, its channel, its formation graph and gains - is warned about on stderr (the
    run still goes: it may be the point of a study)."""
    from licm_swarm import feasibility
    from licm_swarm.supervisor.results import scenario_warnings

    problem = feasibility.unreachable_target(scenario)
    if problem:
        fail(problem)
    for line in scenario_warnings(scenario):
        typer.echo(line, err=True)


@app.command()
def validate(
    file: Annotated[Optional[Path], typer.Argument(help="Scenario TOML file to check (or --shape / --config).")] = None,
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Print the resolved scenario (JSON) and, on stderr, what would work against its run; or the one-line error.

    Every key, its type, default and range: docs/scenario.md."""
    if file is not None and config is not None:
        fail(f"validate {file} --config {config}: give the scenario file once (FILE or --config)")
    config = file if file is not None else config
    if config is None and shape is None:
        fail("validate: give a scenario FILE, --config FILE or --shape NAME (e.g. licm-swarm validate --shape hexagon)")
    scenario = load_scenario(shape, config, agents, set_)
    _warn(scenario)
    typer.echo(json.dumps(scenario_to_dict(scenario), indent=2))


@app.command()
def sim(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: OutOpt = None,
    plots: PlotOpt = True,
    force: ForceOpt = False,
    view: ViewOpt = None,
) -> None:
    """Run a scenario in the in-process engine (all agents vectorised in one process)."""
    from licm_swarm.supervisor.faults import describe
    from licm_swarm.supervisor.sim import run_sim

    _check_out(out, force)
    scenario = load_scenario(shape, config, agents, set_)
    # the engine has the ideal channel and no processes: a scenario with faults would run without them
    unmodelled = [f"faults[{i}] ({describe(f)})" for i, f in enumerate(scenario.faults)]
    unmodelled += [f"channel.{k}={getattr(scenario.channel, k)}" for k in ("loss", "delay", "jitter") if getattr(scenario.channel, k)]
    if unmodelled:
        source = f"--config {config}" if config is not None else "the scenario"
        fail(f"sim: the in-process engine has an ideal channel and no processes, it cannot model {', '.join(unmodelled)}; "
             f"run it with: licm-swarm up {source}")
    _warn(scenario)
    live = _live_view(scenario, view)
    _replace_out(out, force)
    try:
        code = run_sim(scenario, out, plots, view=live)
    finally:
        if live is not None:
            live.close()
    raise typer.Exit(code)


ModeOpt = Annotated[Optional[str], typer.Option("--mode", help="Zenoh mode: peer, client or router (env LICM_ZENOH_MODE).")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option(
    "--connect", help="Endpoint to connect to, e.g. tcp/10.0.0.1:7447 (env LICM_ZENOH_CONNECT, comma-separated).")]
ListenOpt = Annotated[Optional[list[str]], typer.Option("--listen", help="Endpoint to listen on (env LICM_ZENOH_LISTEN).")]
RunIdOpt = Annotated[Optional[str], typer.Option("--run-id", help="Key prefix licm/<run-id>/.", envvar="LICM_RUN_ID")]
WaitOpt = Annotated[float, typer.Option("--wait", help="Seconds to wait for the router / peers to come up.", envvar="LICM_WAIT")]
SecureOpt = Annotated[Optional[Path], typer.Option(
    "--secure", help="Secure run: the credentials made by `licm-swarm secure init` (that DIR, or this role's own "
                     "subdirectory); TLS + mTLS + user/password through a router with access control (docs/deploy.md).",
    envvar="LICM_SECURE_DIR")]


KeyFileOpt = Annotated[Optional[Path], typer.Option(
    "--key-file", help="The run key, the same file for every role of the run (make it with `licm-swarm key FILE`; mode 0600). "
                       "A secure run's roles find it in their credentials directory (run.key).", envvar="LICM_KEY_FILE")]


def _run_key(key_file: Path | None, ep) -> bytes:
    """The run key of a role started by hand (licm_swarm/auth.py), or one line and exit 2 (never the key)."""
    from licm_swarm import auth

    try:
        return auth.load_key(key_file, ep.secure)
    except auth.NoKey as exc:
        fail(str(exc))


def _secure(ep, path: Path | None, role: str, run_id: str | None = None, n: int | None = None):
    """``--secure``: the role's endpoints with its credentials (licm_swarm/secure.py), or one line and exit 2."""
    if path is None:
        return ep
    from licm_swarm import secure

    try:
        return secure.role_endpoints(ep, path, role, run_id, n)
    except secure.SecureError as exc:
        fail(str(exc))


def _check_clock(clock: str | None, rate: float | None) -> None:
    if clock is not None and clock not in ("lockstep", "realtime"):
        fail(f"--clock {clock}: use lockstep or realtime")
    if rate is not None and not 0 < rate <= 10_000:
        fail(f"--rate {rate:g}: the realtime tick rate must be > 0 and <= 10000 (Hz)")


def _role_endpoints(scenario: Scenario, mode: str | None, connect: list[str] | None, listen: list[str] | None, wait: float):
    """The role's endpoints (scenario, environment, flags); a bad mode, endpoint or wait names its flag."""
    import os

    from licm_swarm import zsession

    if not 0 < wait <= 86_400:
        fail(f"--wait {wait:g}: seconds, > 0")
    if mode is not None and mode not in ("peer", "client", "router"):
        fail(f"--mode {mode}: use peer, client or router")
    env = os.environ
    for flag, values, env_key in (("--connect", connect, zsession.ENV_CONNECT), ("--listen", listen, zsession.ENV_LISTEN)):
        given = [f"{flag} {v}" for v in values] if values else [f"{env_key}={v}" for v in zsession._split(env.get(env_key, ""))]
        for label in given:
            v = label.split("=", 1)[1] if not values else label.split(" ", 1)[1]
            problem = zsession.endpoint_problem(v, listening=flag == "--listen")
            if problem:
                fail(f"{label}: {problem}")
    ep = zsession.role_endpoints(scenario.zenoh, mode, connect, listen, wait)
    if ep.mode not in ("peer", "client", "router"):
        fail(f"{zsession.ENV_MODE}={ep.mode}: use peer, client or router")
    if ep.mode == "client" and not ep.connect:
        fail("--mode client needs --connect ENDPOINT (the router), e.g. --connect tcp/10.0.0.1:7447")
    return ep


def _scenario_with_faults(
    shape: str | None, agents: int | None, config: Path | None, set_: list[str] | None, clock: str | None, rate: float | None,
    delay: str | None, jitter: int, loss: str | None, burst: str | None, partition: list[str] | None, kill: list[str] | None,
    freeze: list[str] | None, restart_after: int | None, failover: bool,
) -> Scenario:
    from licm_swarm.supervisor.faults import cli_faults

    _check_clock(clock, rate)
    overrides = list(set_ or [])
    if clock is not None:
        overrides.append(f"clock.mode={json.dumps(clock)}")
    if rate is not None:
        overrides.append(f"clock.rate_hz={rate}")
    if not failover:
        overrides.append("agents.failover=false")
    scenario = load_scenario(shape, config, agents, overrides)
    if rate is not None and scenario.clock.mode != "realtime":
        fail(f"--rate {rate:g}: the lockstep clock has no rate (each tick waits for every agent); "
             "add --clock realtime for a fixed tick rate")
    _check_faults_possible(scenario)
    try:
        extra = cli_faults(delay, jitter, loss, burst, kill or [], freeze or [], partition or [], restart_after,
                           n=scenario.n, k_max=scenario.stop.k_max)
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
    clock: Annotated[Optional[str], typer.Option(
        "--clock", help="lockstep (reproducible barrier) or realtime (fixed rate).")] = None,
    rate: Annotated[Optional[float], typer.Option(
        "--rate", help="Tick rate in Hz of the realtime clock (with --clock realtime; refused with lockstep).")] = None,
    delay: Annotated[Optional[str], typer.Option("--delay", help="Delay every link by D ticks: D, D@START or D@START:END.")] = None,
    jitter: Annotated[int, typer.Option("--jitter", help="Extra uniform delay 0..J ticks (with --delay).")] = 0,
    loss: Annotated[Optional[str], typer.Option("--loss", help="Bernoulli loss on every link: P, P@START or P@START:END.")] = None,
    burst: Annotated[Optional[str], typer.Option(
        "--burst", help="Bursty (Gilbert-Elliott) loss with mean rate P: P[@START[:END]].")] = None,
    partition: Annotated[Optional[list[str]], typer.Option(
        "--partition", help="Cut agents off from the rest: IDS@START:END, e.g. 1,2@100:200.")] = None,
    kill: Annotated[Optional[list[str]], typer.Option(
        "--kill", help="SIGKILL an agent process at a tick: ID@TICK or leader@TICK.")] = None,
    freeze: Annotated[Optional[list[str]], typer.Option(
        "--freeze", help="SIGSTOP an agent, SIGCONT later: ID@TICK:SECONDSs.")] = None,
    restart_after: Annotated[Optional[int], typer.Option(
        "--restart-after", help="Restart killed agents this many ticks later.")] = None,
    failover: Annotated[bool, typer.Option("--failover/--no-failover", help="A live agent takes over when the leader dies.")] = True,
    topology: Annotated[str, typer.Option(
        "--topology", help="auto (default): peer below 48 agents, router from 48; peer: gossip mesh on loopback; "
                           "router: supervisor routes, others are clients (--secure: always the router).",
        envvar="LICM_TOPOLOGY")] = "auto",
    run_id: RunIdOpt = None,
    progress: Annotated[bool, typer.Option("--progress/--quiet", help="Live progress view.")] = True,
    force: ForceOpt = False,
    listen: Annotated[Optional[list[str]], typer.Option(
        "--listen", help="Also listen here for outside sessions, e.g. tcp/127.0.0.1:7447 (default: the scenario's zenoh.listen).")] = None,
    connect: Annotated[Optional[list[str]], typer.Option(
        "--connect", help="The hub also connects here, e.g. an outside router (default: the scenario's zenoh.connect).")] = None,
    wait_for: Annotated[int, typer.Option(
        "--wait-for",
        help="Hold the first tick until N outside sessions have declared a liveliness token under licm/<run-id>/observer/ "
             "(docs/protocol.md).",
    )] = 0,
    wait_for_timeout: Annotated[float, typer.Option(
        "--wait-for-timeout", help="Seconds --wait-for waits (then the run is aborted).")] = 300.0,
    secure: Annotated[bool, typer.Option(
        "--secure", help="TLS + mTLS + user/password through the supervisor's router, which enforces per-role access rules; "
                         "fresh credentials in the run directory (docs/deploy.md).")] = False,
    secure_dir: Annotated[Optional[Path], typer.Option(
        "--secure-dir", help="With --secure: use these credentials (licm-swarm secure init) instead of fresh ones.",
        envvar="LICM_SECURE_DIR")] = None,
    view: ViewOpt = None,
) -> None:
    """Run a scenario as real processes: one world, one OS process per agent, over Zenoh."""
    from licm_swarm.supervisor.launch import TOPOLOGIES, UpOptions, run_up

    if topology not in TOPOLOGIES:
        fail(f"--topology {topology!r}: use {', '.join(TOPOLOGIES[:-1])} or {TOPOLOGIES[-1]}")
    secure = secure or secure_dir is not None
    if secure:
        run_id = _up_secure_checks(topology, listen, connect, wait_for, secure_dir, run_id)
    _check_run_id(run_id)
    _check_out(out, force)
    scenario = _scenario_with_faults(shape, agents, config, set_, clock, rate, delay, jitter, loss, burst, partition, kill, freeze,
                                     restart_after, failover)
    _warn(scenario)
    outside = _up_network(scenario, listen, connect, wait_for, wait_for_timeout)
    if secure:  # the scenario's [zenoh] endpoints too
        _up_secure_checks(topology, list(outside["listen"]), list(outside["connect"]), wait_for, None, run_id)
    if secure_dir is not None:
        _secure_dir_fits(secure_dir, run_id, scenario.n, list(outside["listen"]))
    live = _live_view(scenario, view)
    try:
        code = run_up(scenario, out, UpOptions(topology=topology, plots=plots, progress=progress, run_id=run_id, force_out=force,
                                               secure=secure, secure_dir=secure_dir, view=live, **outside))
    finally:
        if live is not None:
            live.close()
    raise typer.Exit(code)


def _up_secure_checks(topology: str | None, listen: list[str] | None, connect: list[str] | None, wait_for: int,
                      secure_dir: Path | None, run_id: str | None) -> str | None:
    """``up --secure``: flags that contradict it get one line; returns the run id (a given DIR's, if none was asked for)."""
    from licm_swarm import secure

    if topology == "peer":
        fail("--secure --topology peer: a secure run goes through one router that enforces the access rules "
             "(up --secure uses --topology router)")
    if connect:
        fail("--secure --connect: the hub of a secure run is its only router (it holds the access rules); "
             "to run through another router, start the roles by hand (docs/deploy.md)")
    plain = secure.insecure_endpoints(listen or [])
    if plain:
        fail(f"--secure --listen {plain[0]}: not TLS; use tls/HOST:PORT")
    if secure_dir is None:
        return run_id
    try:
        creds = secure.resolve(secure_dir, secure.ROUTER)
    except secure.SecureError as exc:
        fail(str(exc))
    if run_id is not None and run_id != creds.run_id:
        fail(f"--run-id {run_id}: --secure-dir {secure_dir} was made for run id {creds.run_id!r} (its access rules name it)")
    return creds.run_id


def _secure_dir_fits(secure_dir: Path, run_id: str | None, n: int, listen: list[str]) -> None:
    """``up --secure-dir DIR``: made for this run, and its router certificate names the host every
    process reaches the hub at (and the --listen hosts): checked before anything starts."""
    from licm_swarm import secure
    from licm_swarm.supervisor.launch import UpOptions

    try:
        creds = secure.resolve(secure_dir, secure.ROUTER)
        secure.check_run(creds, run_id or "", n)
        hosts = {UpOptions.host: "where every process of the run reaches up's router"}
        for endpoint in listen:
            host = secure.endpoint_host(endpoint)
            if host is not None:
                hosts.setdefault(host, f"where --listen {endpoint} is reached")
        secure.check_hosts(creds, hosts, f"--secure-dir {secure_dir}")
    except secure.SecureError as exc:
        fail(str(exc))


def _up_network(scenario: Scenario, listen: list[str] | None, connect: list[str] | None, wait_for: int, timeout: float) -> dict:
    """``up``'s outside network: --listen / --connect (else the scenario's zenoh.listen / zenoh.connect), the
    --wait-for barrier; what ``up`` does not use of [zenoh] is warned about, not silently dropped."""
    from licm_swarm import zsession

    if not 0 <= wait_for <= 10_000:
        fail(f"--wait-for {wait_for}: a number of outside sessions, >= 0")
    if not 0 < timeout <= 86_400:
        fail(f"--wait-for-timeout {timeout:g}: seconds, > 0")
    chosen = {}
    for flag, values, key in (("--listen", listen, "zenoh.listen"), ("--connect", connect, "zenoh.connect")):
        given = [(f"{flag} {v}", v) for v in values] if values else [(f"{key}: {v}", v) for v in getattr(scenario.zenoh, key.split(".")[1])]
        for label, v in given:
            problem = zsession.endpoint_problem(v, listening=flag == "--listen") or (_cannot_listen(v) if flag == "--listen" else None)
            if problem:
                fail(f"{label}: {problem}")
        chosen[flag] = tuple(v for _, v in given)
    if scenario.zenoh.mode != "peer":
        typer.echo(f"licm-swarm up: warning: zenoh.mode={scenario.zenoh.mode} is not used by up (it sets every process's mode "
                   "itself, see --topology); it applies to roles started by hand", err=True)
    if scenario.zenoh.multicast_scouting:
        typer.echo("licm-swarm up: warning: zenoh.multicast_scouting=true is not used by up (its processes find each other "
                   "through the hub's endpoint); it applies to roles started by hand", err=True)
    return {"listen": chosen["--listen"], "connect": chosen["--connect"], "wait_for": wait_for, "wait_for_timeout": timeout}


def _cannot_listen(endpoint: str) -> str | None:
    """Why a tcp/HOST:PORT endpoint cannot be listened on right now (in use, not this host's address), or None."""
    import socket

    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("?")[0].rpartition(":")
    if proto != "tcp" or port == "0":
        return None
    try:
        with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host.strip("[]"), int(port)))
    except OSError as exc:
        return f"cannot listen there: {exc.strerror or exc}"
    return None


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
    force: ForceOpt = False,
    secure_dir: SecureOpt = None,
    key_file: KeyFileOpt = None,
) -> None:
    """Supervise roles started elsewhere: wait for their tokens, start, watch and record the run.

    Exit codes: 0 arrived, 1 did not arrive or aborted, 2 bad input, 3 cannot connect or the roles
    never came up (no run directory is left then), 130 interrupted."""
    from licm_swarm import zsession
    from licm_swarm.supervisor.launch import UpOptions, run_up

    _check_run_id(run_id)
    _check_out(out, force)
    scenario = load_scenario(shape, config, agents, set_)
    _check_faults_possible(scenario)
    _check_process_faults_supported(
        scenario, "supervise", "it owns no process (the roles run elsewhere); remove them, or run the scenario with licm-swarm up")
    ep = _secure(_role_endpoints(scenario, mode or "client", connect, listen, wait), secure_dir, "supervisor", run_id, scenario.n)
    key = _run_key(key_file, ep)
    zsession.announce("supervise", f"the world's and agents 1..{scenario.n}'s liveliness tokens (up to {wait:g} s), run {run_id!r}")
    code = run_up(scenario, out, UpOptions(plots=plots, progress=progress, run_id=run_id, attach=ep, startup_timeout=wait, force_out=force,
                                           key=key))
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
    secure_dir: SecureOpt = None,
    key_file: KeyFileOpt = None,
) -> None:
    """The world role alone (e.g. in a container); with --mode router it is also the Zenoh router."""
    from licm_swarm import zsession
    from licm_swarm.proc import become_supervised_child
    from licm_swarm.world.node import World

    become_supervised_child()
    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    ep = _secure(_role_endpoints(scenario, mode, connect, listen, wait), secure_dir, "world", run_id, scenario.n)
    timeout = max(wait, 60.0)
    key = _run_key(key_file, ep)
    zsession.announce("world", f"the supervisor's start and agents 1..{scenario.n} (up to {timeout:g} s), run {run_id!r}")
    assert run_id is not None  # the option's default is "default"
    raise typer.Exit(World(scenario, run_id, ep, startup_timeout=timeout, key=key).run())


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
    secure_dir: SecureOpt = None,
    key_file: KeyFileOpt = None,
) -> None:
    """One agent role alone (e.g. in a container)."""
    import signal as _signal

    from licm_swarm import zsession
    from licm_swarm.agent.node import AgentNode
    from licm_swarm.proc import become_supervised_child

    become_supervised_child()
    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    if not 1 <= agent_id <= scenario.n:
        fail(f"--id {agent_id}: not an agent id in 1..{scenario.n}")
    ep = _secure(_role_endpoints(scenario, mode, connect, listen, wait), secure_dir, f"agent-{agent_id}", run_id, scenario.n)
    key = _run_key(key_file, ep)
    zsession.announce(f"agent {agent_id}", f"the world's ticks (they start when the supervisor starts the run), run {run_id!r}")
    assert run_id is not None  # the option's default is "default"
    node = AgentNode(scenario, agent_id, run_id, ep, rejoin, key=key)
    for sig in (_signal.SIGTERM, _signal.SIGINT):
        if _signal.getsignal(sig) is not _signal.SIG_IGN:
            _signal.signal(sig, lambda *_: node.stop.set())
    raise typer.Exit(node.run())


@app.command()
def router(
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    secure_dir: SecureOpt = None,
) -> None:
    """A Zenoh router (a Python session in router mode) for agents in client mode."""
    import signal as _signal
    import threading

    from licm_swarm import zsession
    from licm_swarm.zsession import Endpoints, open_session

    for flag, values in (("--listen", listen), ("--connect", connect)):
        for v in values or []:
            problem = zsession.endpoint_problem(v, listening=flag == "--listen")
            if problem:
                fail(f"{flag} {v}: {problem}")
    default_listen = "tls/0.0.0.0:7447" if secure_dir is not None else "tcp/0.0.0.0:7447"
    endpoints = Endpoints(mode="router", listen=tuple(listen or [default_listen]), connect=tuple(connect or [])).with_env()
    endpoints = _secure(endpoints, secure_dir, "router")
    typer.echo(f"licm-swarm router: starting, listening on {', '.join(endpoints.listen)}"
               + (f", connecting to {', '.join(endpoints.connect)}" if endpoints.connect else "")
               + ("; secure: TLS + mTLS + user/password, access control" if endpoints.secure else ""), err=True)
    stop = threading.Event()
    for sig in (_signal.SIGTERM, _signal.SIGINT):
        _signal.signal(sig, lambda *_: stop.set())
    try:
        with open_session(endpoints):
            typer.echo(f"licm-swarm router: routing on {', '.join(endpoints.listen)}; waiting for clients (Ctrl-C stops)", err=True)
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
    grid: Annotated[Optional[list[str]], typer.Option(
        "--grid", help="Sweep a scenario key: KEY=V1,V2,... (repeatable; values read like --set values).")] = None,
    loss: Annotated[Optional[str], typer.Option(
        "--loss", help="Comma-separated loss probabilities (sweeps channel.loss; --engine up).")] = None,
    delay: Annotated[Optional[str], typer.Option(
        "--delay", help="Comma-separated delays in ticks (sweeps channel.delay; --engine up).")] = None,
    repeats: Annotated[int, typer.Option("--repeats", "-r", help="Runs per cell; run r has seed = base seed + r.")] = 1,
    engine: Annotated[str, typer.Option(
        "--engine", help="up: the emulator (processes over Zenoh); sim: the in-process engine (laws, gains).")] = "up",
    jobs: Annotated[Optional[int], typer.Option("--jobs", "-j", help="Runs at once (default: the cores).")] = None,
    parallel: Annotated[Optional[int], typer.Option("--parallel", hidden=True, help="Old name of --jobs (0: the cores).")] = None,
    out: OutOpt = None,
    plots: PlotOpt = True,
    progress: Annotated[bool, typer.Option("--progress/--quiet", help="Progress bar with ETA.")] = True,
    force: ForceOpt = False,
) -> None:
    """A study: a grid of runs over any scenario keys, with repeats; writes sweep.csv, sweep_cells.csv and figures.

    Re-running the same command on the same --out resumes it: finished runs are not run again.
    Exit codes: 0 every run completed, 1 some run did not complete, 2 bad input, 130 interrupted."""
    import os

    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor import sweep as sw

    if engine not in ("up", "sim"):
        fail(f"--engine {engine}: use up or sim")
    for flag, value in (("--jobs", jobs), ("--parallel", parallel)):
        if value is not None and value < (1 if flag == "--jobs" else 0):
            fail(f"{flag} {value}: runs at once, >= 1" + (" (0: as many as cores)" if flag == "--parallel" else ""))
    if not 1 <= repeats <= 10_000:
        fail(f"--repeats {repeats}: runs per cell, >= 1")
    axes = []
    try:
        for text in grid or []:
            axes.append(sw.parse_grid_flag(text))
        for flag, values, key, kind, upper in (("--loss", loss, "channel.loss", float, 1.0),
                                               ("--delay", delay, "channel.delay", int, float("inf"))):
            if values is not None:
                axes.append(sw.Axis(key, tuple(sw.parse_grid(flag, values, kind, upper=upper)), f"{flag} {values}"))
    except ConfigError as exc:
        fail(str(exc))
    if engine == "sim":
        for a in axes:
            if a.flag.startswith(("--loss", "--delay")):
                fail(f"{a.flag}: --engine sim (the in-process engine) has an ideal channel; sweep {a.key} with --engine up")
    load_scenario(shape, config, agents, set_)  # the base scenario: a bad --set names itself
    source = {"shape": shape, "config": str(config.absolute()) if config is not None else None, "agents": agents}
    try:
        study = sw.plan(source, list(set_ or []), axes, repeats, engine,
                        lambda overrides: resolve(shape=shape, config=config, agents=agents, overrides=overrides))
    except ConfigError as exc:
        fail(str(exc))
    resume = out is not None and (out / sw.SWEEP_FILE).is_file() and not force
    if resume:
        assert out is not None  # resume implies --out
        try:
            old = sw.load_study(out)
        except ConfigError as exc:
            fail(f"--out {out}: {exc}")
        mine = study.to_json()
        if any(old.get(k) != mine[k] for k in ("source", "overrides", "engine")):
            fail(f"--out {out}: holds another sweep (other scenario, --set or --engine); "
                 "use --force to replace it, or another directory")
    else:
        _check_out(out, force)
        if force and out is not None:
            _replace_out(out, force)
            for name in (sw.SWEEP_FILE, "sweep_cells.csv", *(p.name for p in out.glob(".*.log"))):
                (out / name).unlink(missing_ok=True)
    root = out if out is not None else _default_dir(f"sweep-{study.name}")
    n_jobs = jobs or parallel or (os.cpu_count() or 1)
    raise typer.Exit(sw.run_sweep(study, root, n_jobs, progress=progress, plots=plots))


def _default_dir(name: str) -> Path:
    from licm_swarm.supervisor.results import default_run_dir

    return default_run_dir(name)


@app.command()
def compare(
    dirs: Annotated[list[Path], typer.Argument(help="Run directories and/or sweep directories.")],
    out: Annotated[Path, typer.Option("--out", help="Where compare.csv and the figures go (new, empty, or an earlier comparison).")],
    label: Annotated[Optional[list[str]], typer.Option(
        "--label", help="A name per directory, in order (default: the directory's name).")] = None,
) -> None:
    """Compare runs and sweeps side by side: a table (printed and compare.csv) and figures.

    A run directory is one entry; a sweep is one entry per cell (mean and 95 % CI over its repeats).
    Exit codes: 0 written, 2 bad input (not a run or sweep directory, a bad --out)."""
    from licm_swarm.supervisor import compare as cmp

    if label and len(label) != len(dirs):
        fail(f"--label: {len(label)} labels for {len(dirs)} directories; give one per directory or none")
    try:
        cmp.check_out(out, dirs)
        entries = cmp.load_entries(dirs, label)
    except ConfigError as exc:
        fail(str(exc))
    for line in cmp.write_comparison(entries, out):
        typer.echo(line)


@app.command()
def plot(run_dir: Annotated[Path, typer.Argument(help="A run directory or a sweep directory.")]) -> None:
    """(Re)draw the figures of a run directory or of a sweep."""
    from licm_swarm.supervisor import plots

    if (run_dir / "sweep.json").is_file():
        from licm_swarm.supervisor import studyplots

        try:
            for path in studyplots.sweep_figures(run_dir):
                typer.echo(str(path))
        except (OSError, ValueError, KeyError, ConfigError) as exc:
            fail(f"{run_dir}: cannot plot the sweep: {exc}")
        return
    if not (run_dir / "scenario.json").exists():
        fail(f"{run_dir}: not a run directory (no scenario.json)")
    from licm_swarm.supervisor import repair as repairing

    if repairing.needs_repair(run_dir):  # a supervisor that could not finish: the metrics first
        _repair(run_dir)
    try:
        for path in plots.write_all(run_dir):
            typer.echo(str(path))
    except (OSError, ValueError, KeyError) as exc:
        fail(f"{run_dir}: cannot plot: {exc}")


def _repair(run_dir: Path) -> None:
    from licm_swarm.supervisor import repair as repairing

    try:
        m = repairing.repair(run_dir)
    except repairing.RepairError as exc:
        fail(str(exc))
    typer.echo(f"{run_dir}: metrics.json recomputed from the streamed files: {m['ticks']} ticks, not complete (repaired)")


@app.command()
def repair(run_dir: Annotated[Path, typer.Argument(help="A run directory whose supervisor could not finish.")]) -> None:
    """Recompute metrics.json and trajectory.npz of a partial run from its streamed CSV and events."""
    _repair(run_dir)

# -- watch / replay / export (licm_swarm.view) ----------------------------------------------------------
def _live_view(scenario: Scenario, mode: str | None):
    """``--view MODE``: the live viewer the run's loop hands its ticks to, or None; a mode that cannot
    work here (unknown, or the optional extra missing) is one line and exit 2 before anything starts."""
    if mode is None:
        return None
    from licm_swarm.view.live import LiveView, check_mode

    problem = check_mode(mode)
    if problem:
        fail(problem)
    return LiveView(scenario, mode, echo=lambda line: typer.echo(line, err=True))


@app.command()
def view(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (finished or partial).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="The .rrd file (default RUN_DIR/run.rrd).")] = None,
    open_: Annotated[str, typer.Option(
        "--open", help="auto (native window with a display, else only the file), native, web (serve on 127.0.0.1, print the URL), none.")]
    = "auto",
) -> None:
    """Replay a run in the Rerun viewer (scrub along the tick timeline); writes run.rrd next to the run's files."""
    from licm_swarm.view import commands
    from licm_swarm.view.server import ViewerError

    try:
        commands.view(run_dir, out, open_, echo=typer.echo)
    except (commands.CommandError, ViewerError) as exc:
        fail(str(exc))


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (finished or partial).")],
    format_: Annotated[str, typer.Option("--format", help="mcap (Foxglove), gif or mp4 (animation of the paths).")],
    out: Annotated[Optional[Path], typer.Option("--out", help="The file to write (default RUN_DIR/run.FORMAT).")] = None,
    frames: Annotated[int, typer.Option("--frames", help="gif / mp4: at most this many frames (long runs are subsampled).")] = 200,
) -> None:
    """Export a run: an MCAP file with Foxglove schemas, or an animation of the paths."""
    from licm_swarm.view import commands

    try:
        commands.export(run_dir, format_, out, echo=typer.echo, max_frames=frames)
    except commands.CommandError as exc:
        fail(str(exc))
# -- end of watch / replay / export -----------------------------------------------------------------------


secure_app = typer.Typer(no_args_is_help=True, help="Credentials of secure runs (TLS, mTLS, user/password, access control).")
app.add_typer(secure_app, name="secure")


@app.command()
def key(path: Annotated[Path, typer.Argument(help="New file for the run key (mode 0600; an existing file is never overwritten).")]) -> None:
    """Make a run key for roles started by hand: give the same file to every role (--key-file, env LICM_KEY_FILE).

    Every message of a run carries a MAC made with it (docs/protocol.md, Security); `licm-swarm up`
    makes its own key and needs none.  The key is never printed."""
    from licm_swarm import auth

    try:
        auth.write_key_file(path)
    except FileExistsError:
        fail(f"{path}: exists; give a new file (a key is never overwritten)")
    except OSError as exc:
        fail(f"{path}: {exc.strerror or exc}")
    typer.echo(f"{path}: a new run key (mode 0600); give it to every role: --key-file {path}")


@secure_app.command("init")
def secure_init(
    directory: Annotated[Path, typer.Argument(help="New (or empty) directory for the credentials.")],
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    run_id: Annotated[str, typer.Option("--run-id", help="The run id the access rules are made for.", envvar="LICM_RUN_ID")] = "default",
    host: Annotated[Optional[list[str]], typer.Option(
        "--host", help="A name or address the router is reached at (repeatable; its certificate's subjectAltName), "
                       "beside localhost and 127.0.0.1. Default: localhost, 127.0.0.1, router, world (compose's service names).")] = None,
    loopback: Annotated[bool, typer.Option(
        "--loopback/--no-loopback", help="Keep localhost and 127.0.0.1 beside the --host names (this machine can run it).")] = True,
    days: Annotated[int, typer.Option("--days", min=1, max=3650, help="Validity of the certificates.")] = 30,
) -> None:
    """Generate a secure run's CA, certificates, passwords and the router's access rules (from the scenario) into DIRECTORY."""
    from licm_swarm import secure

    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    asked = tuple(host) if host else secure.DEFAULT_HOSTS
    hosts = tuple(dict.fromkeys((*secure.LOOPBACK_HOSTS, *asked) if loopback else
                                (h for h in asked if h not in secure.LOOPBACK_HOSTS)))
    if not hosts:
        fail("secure init --no-loopback: give the router's --host names (there is no other)")
    try:
        written = secure.init(directory, run_id, scenario.n, hosts, days)
    except secure.SecureError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"{directory}: {exc.strerror or exc}")
    # names only: nothing secret is ever printed
    typer.echo(f"{directory}: CA, router certificate ({', '.join(hosts)}), credentials of "
               f"world, supervisor and agents 1..{scenario.n}, access rules for run {run_id!r} ({len(written)} files; "
               f"private keys and passwords mode 0600)")


@app.command()
def compose(
    shape: ShapeOpt = None,
    agents: AgentsOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    image: Annotated[str, typer.Option(
        "--image", help="Image of every service (the world's service builds it).")] = "licm-swarm:latest",
    port: Annotated[int, typer.Option("--port", min=1, max=65535, help="Port of the world's Zenoh router.")] = 7447,
    run_id: Annotated[Optional[str], typer.Option(
        "--run-id", help="Default LICM_RUN_ID in the file (default: the scenario's name).")] = None,
    secure_dir: Annotated[Optional[Path], typer.Option(
        "--secure", help="A secure run with these credentials (licm-swarm secure init DIR --host world ...): TLS endpoints, "
                         "each service mounts only its own credentials; the run id is the credentials'.")] = None,
) -> None:
    """Print a docker-compose file for the scenario: the world as router, one service per agent, a supervisor."""
    from licm_swarm.supervisor.compose import compose_yaml

    _check_run_id(run_id)
    scenario = load_scenario(shape, config, agents, set_)
    if secure_dir is not None:
        run_id = _compose_secure_run_id(secure_dir, run_id, scenario.n)
    typer.echo(compose_yaml(scenario, shape, agents, None if config is None else str(config), set_, image, port, run_id,
                            None if secure_dir is None else str(secure_dir)), nl=False)


def _compose_secure_run_id(secure_dir: Path, run_id: str | None, n: int) -> str:
    """``compose --secure DIR``: DIR fits the scenario and names compose's router host; the run id is DIR's."""
    from licm_swarm import secure

    try:
        creds = secure.resolve(secure_dir, secure.ROUTER)
        secure.check_run(creds, run_id or creds.run_id, n)
        hosts = json.loads((secure_dir / secure.MANIFEST).read_text()).get("hosts", [])
    except secure.SecureError as exc:
        fail(str(exc))
    except (OSError, ValueError) as exc:
        fail(f"--secure {secure_dir}: cannot read {secure.MANIFEST}: {exc}")
    if "world" not in hosts:
        fail(f"--secure {secure_dir}: the router's certificate does not name the host 'world' (the compose service); "
             f"make it with licm-swarm secure init DIR --host world ...")
    return creds.run_id


def _view_flag_default(argv: list[str]) -> list[str]:
    """``--view`` given without a mode (last, or followed by another option) means ``--view auto``."""
    out = []
    for k, arg in enumerate(argv):
        out.append(arg)
        if arg == "--view" and (k + 1 == len(argv) or argv[k + 1].startswith("-")):
            out.append("auto")
    return out


def main() -> None:
    from typer.exceptions import TyperException

    sys.argv[1:] = _view_flag_default(sys.argv[1:])
    interrupted = []

    def on_sigint(signum: int, frame: Any) -> None:  # Python's own behaviour, remembered
        interrupted.append(signum)
        raise KeyboardInterrupt

    if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
        _signal.signal(_signal.SIGINT, on_sigint)
    try:
        code = app(standalone_mode=False)
        # typer turns a KeyboardInterrupt that no command caught into exit code 130, silently
        if code == 130 and interrupted and not Interruption.said:
            typer.echo("licm-swarm: interrupted", err=True)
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
