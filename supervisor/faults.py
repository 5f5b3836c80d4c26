"""Fault injection: CLI shorthands for the ``[[faults]]`` schedule, and the process faults
(crash = SIGKILL, freeze = SIGSTOP/SIGCONT) that the supervisor carries out at a tick.

Channel faults (delay, loss, burst, partition) are carried out by the world, which owns the
radio (``world/channel.py``, :class:`LinkConditions`); the supervisor only owns processes.
"""

from __future__ import annotations

import re
import signal
import time
from dataclasses import dataclass, field
from typing import Callable

from pydantic import ValidationError

from licm_swarm.config import ConfigError, FaultConfig, format_validation_error

_KILL = re.compile(r"^(leader|\d+)@(\d+)$")
_FREEZE = re.compile(r"^(leader|\d+)@(\d+):(\d+(?:\.\d+)?)s$")
_WINDOW = re.compile(r"^(-?\d+(?:\.\d+)?)(?:@(-?\d+)(?::(-?\d+))?)?$")
PROCESS_KINDS = ("crash", "freeze")
CHANNEL_KINDS = ("delay", "loss", "burst", "partition")


def _fault(flag: str, text: str, **fields: object) -> FaultConfig:
    try:
        return FaultConfig(**fields)
    except ValidationError as err:
        raise ConfigError(f"{flag} {text!r}: {format_validation_error(err)}") from None


def parse_kill(text: str, restart_after: int | None) -> FaultConfig:
    """``2@300`` or ``leader@400``: SIGKILL that agent's process at that tick."""
    m = _KILL.match(text.strip())
    if not m:
        raise ConfigError(f"--kill {text!r}: expected ID@TICK or leader@TICK, e.g. 2@300")
    return _fault("--kill", text, kind="crash", target=m.group(1), start=int(m.group(2)), restart_after=restart_after)


def parse_freeze(text: str) -> FaultConfig:
    """``3@100:2s``: SIGSTOP agent 3 at tick 100, SIGCONT two seconds later."""
    m = _FREEZE.match(text.strip())
    if not m:
        raise ConfigError(f"--freeze {text!r}: expected ID@TICK:SECONDSs, e.g. 3@100:2s")
    return _fault("--freeze", text, kind="freeze", target=m.group(1), start=int(m.group(2)), duration_s=float(m.group(3)))


def parse_window(flag: str, text: str, unit: str = "") -> tuple[float, int, int | None]:
    """``VALUE`` or ``VALUE@START`` or ``VALUE@START:END`` -> (value, start, end); VALUE, START and END >= 0."""
    m = _WINDOW.match(text.strip())
    if not m:
        raise ConfigError(f"{flag} {text!r}: expected VALUE, VALUE@START or VALUE@START:END")
    value = float(m.group(1))
    if value < 0:
        raise ConfigError(f"{flag} {text!r}: must be >= 0" + (f" ({unit})" if unit else ""))
    start, end = int(m.group(2) or 0), int(m.group(3)) if m.group(3) else None
    if start < 0 or (end is not None and end < 0):
        raise ConfigError(f"{flag} {text!r}: ticks START and END must be >= 0")
    return value, start, end


def cli_faults(
    delay: str | None, jitter: int, loss: str | None, burst: str | None, kills: list[str], freezes: list[str],
    partitions: list[str], restart_after: int | None, n: int | None = None, k_max: int | None = None,
) -> list[dict]:
    """The fault tables that the ``up`` flags ask for (appended to the scenario's ``[[faults]]``).

    With ``n`` and ``k_max`` (the scenario's agent count and ``stop.k_max``), a fault that cannot
    happen - an agent id not in 1..n, a start at or after k_max - is refused naming its flag."""
    out: list[tuple[str, FaultConfig]] = []  # (flag and text, fault)
    if not 0 <= jitter <= 10_000:
        raise ConfigError(f"--jitter {jitter}: must be >= 0 and <= 10000 (ticks)")
    if restart_after is not None:
        if restart_after < 1:
            raise ConfigError(f"--restart-after {restart_after}: must be >= 1 (ticks)")
        if not kills:
            raise ConfigError(f"--restart-after {restart_after}: restarts the agents of --kill; there is no --kill")
    if delay is not None or jitter:
        value, start, end = parse_window("--delay", delay or "0", "ticks")
        if value != int(value):
            raise ConfigError(f"--delay {delay!r}: ticks are whole numbers")
        out.append((f"--delay {delay!r}" if delay is not None else f"--jitter {jitter}",
                    _fault("--delay", delay or "0", kind="delay", ticks=int(value), jitter=jitter, start=start, end=end)))
    if loss is not None:
        p, start, end = parse_window("--loss", loss, "a probability")
        if not 0 <= p <= 1:
            raise ConfigError(f"--loss {loss!r}: a probability in [0, 1]")
        out.append((f"--loss {loss!r}", _fault("--loss", loss, kind="loss", p=p, start=start, end=end)))
    if burst is not None:
        p, start, end = parse_window("--burst", burst, "the mean loss rate")
        if not 0 < p < 1:
            raise ConfigError(f"--burst {burst!r}: the mean loss rate, in (0, 1)")
        # Gilbert-Elliott with a lossless good state and a lossy bad state; the stationary share of
        # the bad state, p_gb / (p_gb + p_bg), is the mean loss rate p; mean burst 4 ticks where
        # that is possible (p <= 0.8), longer bursts above
        p_bg = min(0.25, 1.0 - p)
        p_gb = min(1.0, p * p_bg / (1.0 - p))
        out.append((f"--burst {burst!r}", _fault("--burst", burst, kind="burst", p_good_bad=p_gb, p_bad_good=p_bg, loss_bad=1.0,
                                                 start=start, end=end)))
    for text in partitions:
        try:
            ids, window = text.split("@", 1) if "@" in text else (text, "0")
            first, _, after = window.partition(":")
            agents = [int(a) for a in ids.split(",") if a]
            fault = _fault("--partition", text, kind="partition", agents=agents, start=int(first), end=int(after) if after else None)
        except ValueError:
            raise ConfigError(f"--partition {text!r}: expected IDS@START:END, e.g. 1,2@100:200") from None
        out.append((f"--partition {text!r}", fault))
    out += [(f"--kill {k!r}", parse_kill(k, restart_after)) for k in kills]
    out += [(f"--freeze {f!r}", parse_freeze(f)) for f in freezes]
    if n is not None and k_max is not None:
        for label, fault in out:
            problem = impossible(fault, n, k_max)
            if problem:
                raise ConfigError(f"{label}: {problem}")
    return [f.model_dump(mode="json") for _, f in out]


def impossible(fault: FaultConfig, n: int, k_max: int) -> str | None:
    """Why ``fault`` cannot happen in a run of ``n`` agents that ends by tick ``k_max`` (None if it can)."""
    ids = list(fault.agents) + [i for pair in fault.links or [] for i in pair]
    if fault.target is not None and fault.target.isdigit():
        ids.append(int(fault.target))
    bad = sorted({i for i in ids if not 1 <= i <= n})
    if bad:
        return f"{'agent' if len(bad) == 1 else 'agents'} {', '.join(map(str, bad))} not in 1..{n}"
    if fault.start >= k_max:
        return f"starts at tick {fault.start}, but the run ends by stop.k_max = {k_max}"
    if fault.kind == "crash" and fault.restart_after and fault.start + fault.restart_after >= k_max:
        return (f"the restart {fault.restart_after} ticks after tick {fault.start} would come at or after "
                f"stop.k_max = {k_max}")
    return None


def describe(fault: FaultConfig) -> str:
    """A short name for a fault in a message: ``crash 2@100``, ``loss 0.2@0``."""
    if fault.kind in PROCESS_KINDS:
        return f"{fault.kind} {fault.target}@{fault.start}"
    value = {"delay": fault.ticks or fault.ms, "loss": fault.p, "burst": fault.p_good_bad,
             "partition": ",".join(map(str, fault.agents))}[fault.kind]
    return f"{fault.kind} {value:g}@{fault.start}" if isinstance(value, float) else f"{fault.kind} {value}@{fault.start}"


@dataclass
class ProcessFault:
    fault: FaultConfig
    done: bool = False
    agent: int | None = None  # resolved target (1-based)
    resume_at: float | None = None  # freeze: wall time of SIGCONT
    resume_tick: int | None = None
    restart_tick: int | None = None


@dataclass
class ProcessFaults:
    """Carries out crash and freeze faults as the run's ticks pass.

    ``kill`` / ``stop`` / ``cont`` / ``restart`` act on an agent id; the supervisor passes its
    own process operations in, so this schedule is testable without processes.
    """

    faults: list[FaultConfig]
    signal_agent: Callable[[int, int], bool]  # (agent id, signal) -> was it alive
    restart_agent: Callable[[int], None]
    log: Callable[..., None]
    pending: list[ProcessFault] = field(init=False)
    kill_times: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.pending = [ProcessFault(f) for f in self.faults if f.kind in ("crash", "freeze")]

    def on_tick(self, tick: int, leader_id: int) -> None:
        now = time.time()
        for pf in self.pending:
            f = pf.fault
            if not pf.done and pf.agent is None and tick >= f.start:
                pf.agent = leader_id if f.target == "leader" else int(str(f.target))
                if f.kind == "crash":
                    self.kill_times[pf.agent] = time.time()
                    alive = self.signal_agent(pf.agent, signal.SIGKILL)
                    self.log("crash", tick, agent=pf.agent, signal="SIGKILL", was_alive=alive, target=f.target)
                    if f.restart_after:
                        pf.restart_tick = tick + f.restart_after
                    else:
                        pf.done = True
                else:
                    alive = self.signal_agent(pf.agent, signal.SIGSTOP)
                    self.log("freeze", tick, agent=pf.agent, signal="SIGSTOP", was_alive=alive, target=f.target)
                    pf.resume_at = now + f.duration_s if f.duration_s else None
                    pf.resume_tick = f.end
            elif not pf.done and pf.agent is not None:
                if f.kind == "crash" and pf.restart_tick is not None and tick >= pf.restart_tick:
                    self.restart_agent(pf.agent)
                    self.log("restart", tick, agent=pf.agent)
                    pf.done = True
        self.poll(tick)

    def restart_now(self, agent: int, tick: int) -> bool:
        """Restart a crashed agent whose restart is due, ahead of its own tick: under lockstep the
        world holds the clock at the restart tick and asks for it.  False if none is pending."""
        for pf in self.pending:
            if pf.fault.kind == "crash" and not pf.done and pf.agent == agent and pf.restart_tick is not None:
                self.restart_agent(agent)
                self.log("restart", tick, agent=agent)
                pf.done = True
                return True
        return False

    def poll(self, tick: int | None = None) -> None:
        """Resume frozen agents whose time is up (called every tick and while waiting)."""
        now = time.time()
        for pf in self.pending:
            if pf.done or pf.fault.kind != "freeze" or pf.agent is None:
                continue
            by_time = pf.resume_at is not None and now >= pf.resume_at
            if by_time or (pf.resume_tick is not None and tick is not None and tick >= pf.resume_tick):
                self.signal_agent(pf.agent, signal.SIGCONT)
                self.log("resume", tick if tick is not None else -1, agent=pf.agent, signal="SIGCONT")
                pf.done = True

    def resume_all(self) -> None:
        """Never leave a stopped process behind."""
        for pf in self.pending:
            if pf.fault.kind == "freeze" and pf.agent is not None and not pf.done:
                self.signal_agent(pf.agent, signal.SIGCONT)
                pf.done = True
