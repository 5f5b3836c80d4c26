"""Scenario configuration: one frozen pydantic model per section, loaded from TOML plus overrides.

Agent ids are 1-based everywhere a user sees them (the paper's numbering: agent ``N`` is the
leader); arrays inside the code are 0-based.  ``load`` merges a TOML file (or a built-in shape)
with ``--set key.path=value`` overrides and validates the result once; every later consumer gets
a frozen :class:`Scenario` it can trust.
"""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class ConfigError(ValueError):
    """A configuration problem, worded as one line for the user."""


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = tuple[Finite, Finite]


class AgentsConfig(_Section):
    """The agents: initial poses, the interaction graph and the desired formation."""

    initial: list[tuple[Finite, Finite, Finite]] = Field(
        description="Initial pose of each agent as [x, y, theta] (paper's q_ini rows; theta in rad).",
        min_length=1,
        max_length=100_000,
    )
    adjacency: list[list[int]] | None = Field(
        default=None,
        description="N x N adjacency matrix a_ij in {0, 1} (paper's A). Give this or `edges`.",
    )
    edges: list[tuple[int, int]] | None = Field(
        default=None,
        description="Undirected edges as 1-based agent id pairs; an alternative to `adjacency` for large N.",
    )
    offsets: tuple[list[Finite], list[Finite]] = Field(
        description="Desired offsets from the leader, paper's 2 x N d~ (row 1: x, row 2: y).",
    )
    leader: int | None = Field(
        default=None, ge=1, description="1-based id of the leader; default N (the paper's choice)."
    )
    failover: bool = Field(
        True,
        description="When the leader dies, the live agent with the highest id takes its role (beyond the paper).",
    )

    start_jitter: float = Field(
        0.0, ge=0, le=1e3,
        description="Displace every initial position by a uniform draw in [-start_jitter, start_jitter] per axis, from "
        "the scenario's seed (0: the starts as given): runs over seeds (sweep --repeats) then sample the starts.",
    )
    repair: bool = Field(
        True,
        description="An agent whose formation neighbours have all crashed takes every live agent as its neighbour "
        "(offsets from the formation) until one of them is back (beyond the paper; false: the paper's fixed graph).",
    )

    @field_validator("initial", mode="before")
    @classmethod
    def _poses_have_theta(cls, value: Any) -> Any:
        """A pose of two numbers is a pose without its heading: said so, not "initial.0.2: Field required"."""
        if isinstance(value, list):
            for i, pose in enumerate(value):
                if isinstance(pose, (list, tuple)) and len(pose) != 3:
                    raise ValueError(f"agent {i + 1}'s pose {list(pose)} has {len(pose)} numbers: each pose needs x, y, θ "
                                     "(3 numbers, θ in rad)")
        return value

    @field_validator("offsets", mode="before")
    @classmethod
    def _offsets_are_two_rows(cls, value: Any) -> Any:
        """Offsets given as one [x, y] pair per agent (N x 2): the shape given and the one expected."""
        if isinstance(value, (list, tuple)) and value and all(isinstance(r, (list, tuple)) for r in value) and len(value) != 2:
            widths = sorted({len(r) for r in value})
            given = f"{len(value)} x {widths[0]}" if len(widths) == 1 else f"{len(value)} rows"
            pairs = " (one [x, y] pair per agent: transpose it)" if widths == [2] else ""
            raise ValueError(f"given as {given}{pairs}; offsets are 2 x N: [[x1, ..., xN], [y1, ..., yN]] (row x, row y)")
        return value

    @model_validator(mode="after")
    def _check_shapes(self) -> AgentsConfig:
        n = len(self.initial)
        if (self.adjacency is None) == (self.edges is None):
            raise ValueError("give exactly one of `adjacency` (N x N matrix) or `edges` (id pairs)")
        if self.adjacency is not None:
            if len(self.adjacency) != n or any(len(row) != n for row in self.adjacency):
                raise ValueError(f"adjacency must be a square {n} x {n} matrix (one row per agent)")
            for i, row in enumerate(self.adjacency):
                for j, a in enumerate(row):
                    if a not in (0, 1):
                        raise ValueError(f"adjacency[{i}][{j}] = {a}: entries must be 0 or 1")
                    if i == j and a:
                        raise ValueError(f"adjacency[{i}][{i}] = 1: an agent is not its own neighbour")
        if self.edges is not None:
            for a, b in self.edges:
                if not (1 <= a <= n and 1 <= b <= n) or a == b:
                    raise ValueError(f"edge ({a}, {b}) must join two different ids in 1..{n}")
        if len(self.offsets[0]) != n or len(self.offsets[1]) != n:
            raise ValueError(
                f"offsets must be 2 x {n} (row x, row y; one column per agent), "
                f"got 2 x ({len(self.offsets[0])}, {len(self.offsets[1])})"
            )
        leader = self.leader if self.leader is not None else n
        if leader > n:
            raise ValueError(f"leader {leader} is not an agent id in 1..{n}")
        if self.offsets[0][leader - 1] != 0 or self.offsets[1][leader - 1] != 0:
            raise ValueError(f"the leader's offset (column {leader}) must be (0, 0)")
        return self

    @property
    def n(self) -> int:
        return len(self.initial)

    @property
    def leader_id(self) -> int:
        """1-based id of the leader."""
        return self.leader if self.leader is not None else self.n

    def edge_list(self) -> list[tuple[int, int]]:
        """Undirected edges as sorted 0-based pairs (i < j), no duplicates."""
        pairs: set[tuple[int, int]] = set()
        if self.adjacency is not None:
            for i, row in enumerate(self.adjacency):
                for j, a in enumerate(row):
                    if a or self.adjacency[j][i]:
                        pairs.add((min(i, j), max(i, j)))
        else:
            for a, b in self.edges or []:
                pairs.add((min(a, b) - 1, max(a, b) - 1))
        return sorted(pairs)


class EnvironmentConfig(_Section):
    """The world the agents move in."""

    obstacles: list[Point] = Field(default_factory=list, description="Point obstacles [x, y].")
    target: Point = Field(description="The leader's target q_t.")


# Gains the paper leaves open, per law: what each law was tuned with (docs/law.md).
# A scenario that does not set them gets its law's values (see Scenario._law_defaults).
LAW_GAINS: dict[str, dict[str, float]] = {"licm": {"epsilon": 0.4, "kappa": 0.4}, "paper": {"epsilon": 0.2, "kappa": 0.05}}
# The bound on gain x degree x dt that keeps each law's consensus step inside the unit circle on any
# graph (docs/graphs.md, "The stability condition"); 0 leaves the gains as they are.  It applies to the
# gains a law picks for itself: a scenario that sets epsilon or kappa gets exactly those gains
# (and a warning when they leave the unit circle), unless it sets step_bound too.
LAW_STEP_BOUND: dict[str, float] = {"licm": 0.8, "paper": 0.0}


class ControlConfig(_Section):
    """Which control law the agents run, and the parameters of the default law's departures."""

    law: str = Field(
        "licm",
        min_length=1,
        max_length=300,
        description="'licm' (default: bounded leader goal, neighbour-velocity feed-forward, goal clear of bodies), "
        "'paper' (eq. 13/15/16 literally, one saturation of the summed command), a law an installed package "
        "registers (entry-point group licm_swarm.laws; `licm-swarm laws` lists them) or 'package.module:Name' "
        "(docs/laws.md).",
    )
    params: dict[str, Any] = Field(
        default_factory=dict,
        description="The law's own parameters ([control.params]), validated by its Params model; recorded with "
        "their defaults filled in. The built-in laws take none (their parameters are the sections below).",
    )
    leader_speed: float = Field(
        0.06, gt=0, le=1e3, description="licm: bound on the leader's goal term, below v_max so followers keep spare speed."
    )
    velocity_window: int = Field(
        2, ge=0, le=1000,
        description="licm: a neighbour's velocity is estimated over at most this many ticks of its broadcasts (0: no feed-forward).",
    )
    delayed_neighbours: Literal["hold", "extrapolate"] = Field(
        "hold",
        description="licm: a neighbour whose newest pose arrived late (a delayed channel) is taken as heard: no "
        "extrapolation, no velocity copy, so the consensus step stays a convex combination and settles under any "
        "delay ('hold'); or moved on by its estimated velocity and copied ('extrapolate', the earlier law). A pose "
        "lost on an undelayed channel is extrapolated either way.",
    )
    feedforward_gain: float = Field(
        0.95, ge=0, le=1,
        description="licm: weight of the neighbours' mean velocity in a follower's command (0: no feed-forward); "
        "below 1: the lag it leaves is what makes the leader wait (1 arrives sooner, further out of shape).",
    )


    @model_validator(mode="after")
    def _check_law(self) -> ControlConfig:
        """The law exists and takes these parameters (imported here: a bad name fails before anything starts)."""
        from licm_swarm.agent.laws import LawError, validate_params

        try:
            params = validate_params(self.law, self.params)
        except LawError as exc:
            raise ValueError(str(exc)) from None
        return self if params == self.params else self.model_copy(update={"params": params})


class GainsConfig(_Section):
    """Control gains (the paper gives none; epsilon and kappa default per law, see LAW_GAINS)."""

    epsilon: float = Field(0.4, gt=0, le=10, description="Follower consensus gain (eq. 12, 16); default 0.4 (licm), 0.2 (paper).")
    gamma: float = Field(0.1, gt=0, le=10, description="Leader attraction gain toward the target (eq. 5, 13).")
    kappa: float = Field(
        0.4,
        ge=0,
        le=10,
        description="Leader coupling to its neighbours (eq. 13); default 0.4 (licm: added after the goal term is "
        "bounded, so the leader waits), 0.05 (paper: below epsilon, so that a member that cannot reach its slot "
        "slows the leader without holding it off the target).",
    )
    step_bound: float = Field(
        0.8, ge=0, lt=2,
        description="Each agent's consensus gain is min(gain, step_bound / (degree x dt)), its degree the number of its "
        "formation neighbours: the discrete consensus step stays inside the unit circle on any graph. Default 0.8 "
        "(licm; the paper's rings keep their gains), 0 (paper law, or gains.epsilon/kappa set: the gains as given).",
    )
    mu: float = Field(0.02, ge=0, le=10, description="Weight of the repulsive force (eq. 15, 16).")
    k_r: float = Field(1.0, ge=0, le=100, description="Repulsion gain (eq. 7).")
    rho_m: float = Field(1.0, gt=0, le=100, description="Obstacle action distance (eq. 7).")
    rho_a: float = Field(0.6, gt=0, le=100, description="Action distance of another agent's repulsion.")


class SrmConfig(_Section):
    """Stress response mechanism (eq. 9): detection of a local minimum and the kick Gamma."""

    enabled: bool = Field(True, description="Add Gamma when a local minimum is detected.")
    magnitude: float = Field(0.5, gt=0, lt=1, description="|Gamma|, in (0, 1) as the paper asks.")
    force_ratio: float = Field(
        0.1, gt=0, lt=1, description="LMP when |resultant| < force_ratio * |goal force| under repulsion."
    )
    min_goal_force: float = Field(
        1e-3, ge=0, description="Below this goal force an agent is at its goal, not in a minimum."
    )
    window: int = Field(3, ge=1, le=1000, description="Ticks the LMP condition must hold to trigger.")
    hold: int = Field(15, ge=1, le=10_000, description="Ticks Gamma stays on after a trigger (hysteresis).")
    stall_window: int = Field(20, ge=1, le=10_000, description="Ticks over which progress is measured.")
    stall_distance: float = Field(
        0.05, ge=0, le=1e6, description="Net motion below this over stall_window, under repulsion, is a stall."
    )
    stall_goal_force: float = Field(
        0.05, ge=0, le=1e6, description="A stall counts only while the goal force exceeds this (far from the goal)."
    )


class LimitsConfig(_Section):
    """Physical limits and sensing."""

    v_max: float = Field(0.1, gt=0, le=1e3, description="Speed limit (distance per unit time).")
    dt: float = Field(1.0, gt=0, le=10, description="Time step of q[k+1] = q[k] + dt u[k] (paper: 1).")
    agent_radius: float = Field(0.1, ge=0, le=10, description="Body radius for collision accounting.")
    obstacle_radius: float = Field(0.0, ge=0, le=10, description="Obstacle radius for collision accounting.")
    rho_com: float = Field(10.0, gt=0, le=1e6, description="Radio range: broadcasts reach agents within it (eq. 3).")
    sensing_range: float = Field(3.0, gt=0, le=1e6, description="Obstacles within it are reported to an agent.")


class StopConfig(_Section):
    """When a run ends."""

    k_max: int = Field(800, ge=1, le=10_000_000, description="Maximum number of ticks (paper: 800).")
    arrival_tolerance: float = Field(0.1, gt=0, description="Leader within this distance of the target: arrived.")
    formation_tolerance: float = Field(
        0.05, gt=0, description="Stop once arrived and the formation error is below this."
    )
    transit_from: int = Field(
        60, ge=0, le=10_000_000,
        description="First tick of the transit window (to the last tick) of transit_formation_error_max/rms: "
        "after the formation has formed from its start.",
    )


class ChannelConfig(_Section):
    """The emulated radio between agents (world side)."""

    loss: float = Field(0.0, ge=0, le=1, description="Bernoulli loss probability per delivered message.")
    delay: int = Field(0, ge=0, le=10_000, description="Fixed delay in ticks (lockstep).")
    jitter: int = Field(0, ge=0, le=10_000, description="Extra uniform delay of 0..jitter ticks.")
    stale_after: int = Field(
        5, ge=1, le=1_000_000, description="An agent drops a neighbour whose latest pose is older than this (ticks)."
    )


class ClockConfig(_Section):
    """How the world advances time."""

    mode: Literal["lockstep", "realtime"] = Field("lockstep", description="lockstep barrier or fixed-rate realtime.")
    rate_hz: float = Field(20.0, gt=0, le=10_000, description="Tick rate of the realtime clock.")
    deadline_ms: float = Field(2000.0, gt=0, le=600_000, description="Lockstep: wait this long for a late agent.")
    hold_limit: int = Field(
        10, ge=0, le=1_000_000, description="A missing command is held this many ticks, then the agent stops (watchdog)."
    )


class ZenohConfig(_Section):
    """How processes reach each other."""

    mode: Literal["peer", "client"] = Field("peer", description="Session mode of world and agents.")
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to, e.g. tcp/127.0.0.1:7447.")
    listen: list[str] = Field(default_factory=list, description="Endpoints to listen on.")
    multicast_scouting: bool = Field(False, description="Zenoh multicast scouting (off: loopback only).")


class FaultConfig(_Section):
    """One scheduled fault (``[[faults]]``); ticks are the world's ticks, ids 1-based.

    Channel faults (delay, loss, burst, partition) act on the links for ``start <= tick < end``;
    process faults (crash, freeze) hit the target's OS process at ``start``.
    """

    kind: Literal["delay", "loss", "burst", "partition", "crash", "freeze"] = Field(description="What goes wrong.")
    start: int = Field(0, ge=0, description="First tick of the fault.")
    end: int | None = Field(None, ge=1, description="First tick after it (channel faults, freeze); default: to the end.")
    links: list[tuple[int, int]] | None = Field(
        None, description="Directed links [sender, receiver] it acts on (delay, loss, burst); default all."
    )
    agents: list[int] = Field(default_factory=list, description="partition: the ids cut off from the rest.")
    target: str | None = Field(
        None, description="crash / freeze: an agent id (an integer or its digits: 2 or \"2\"), or 'leader' (the leader at that tick)."
    )
    ticks: int = Field(0, ge=0, le=10_000, description="delay: extra delay in ticks.")
    jitter: int = Field(0, ge=0, le=10_000, description="delay: extra uniform 0..jitter ticks.")
    ms: float = Field(0.0, ge=0, le=600_000, description="delay in milliseconds (realtime clock; rounded up to ticks).")
    jitter_ms: float = Field(0.0, ge=0, le=600_000, description="jitter in milliseconds (realtime clock).")
    p: float = Field(0.0, ge=0, le=1, description="loss: Bernoulli drop probability.")
    p_good_bad: float = Field(0.05, ge=0, le=1, description="burst: P(good -> bad) per tick (Gilbert-Elliott).")
    p_bad_good: float = Field(0.3, ge=0, le=1, description="burst: P(bad -> good) per tick.")
    loss_good: float = Field(0.0, ge=0, le=1, description="burst: loss probability in the good state.")
    loss_bad: float = Field(1.0, ge=0, le=1, description="burst: loss probability in the bad state.")
    restart_after: int | None = Field(None, ge=1, description="crash: restart the process this many ticks later.")
    duration_s: float | None = Field(None, gt=0, le=3600, description="freeze: resume (SIGCONT) after this many seconds.")

    @field_validator("target", mode="before")
    @classmethod
    def _target_id(cls, value: Any) -> Any:
        """TOML ``target = 2`` is the agent id 2, as ``target = "2"`` (not a bool: ``true`` is no id)."""
        return str(value) if type(value) is int else value

    @model_validator(mode="after")
    def _check(self) -> FaultConfig:
        if self.end is not None and self.end <= self.start:
            raise ValueError(f"end ({self.end}) must be after start ({self.start})")
        if self.kind in ("crash", "freeze"):
            if self.target is None or not (self.target == "leader" or self.target.isdigit()):
                raise ValueError(f"{self.kind} needs target = an agent id or 'leader', got {self.target!r}")
            if self.kind == "freeze" and self.duration_s is None and self.end is None:
                raise ValueError("freeze needs duration_s (seconds) or end (tick)")
        if self.kind == "partition" and not self.agents:
            raise ValueError("partition needs agents = [ids cut off from the rest]")
        return self


class Scenario(_Section):
    """A whole run: what the world, the agents and the supervisor share."""

    name: str = Field("scenario", min_length=1, max_length=100, description="Label of the run.")
    seed: int = Field(0, ge=0, description="Seed of every random draw (channel, generated starts).")
    agents: AgentsConfig
    environment: EnvironmentConfig
    control: ControlConfig = ControlConfig()
    gains: GainsConfig = GainsConfig()
    srm: SrmConfig = SrmConfig()
    limits: LimitsConfig = LimitsConfig()
    stop: StopConfig = StopConfig()
    channel: ChannelConfig = ChannelConfig()
    clock: ClockConfig = ClockConfig()
    zenoh: ZenohConfig = ZenohConfig()
    faults: list[FaultConfig] = Field(default_factory=list, description="Fault schedule ([[faults]] tables).")

    @model_validator(mode="before")
    @classmethod
    def _law_defaults(cls, data: Any) -> Any:
        """Gains a scenario leaves unset take its law's values (resolved here, so scenario.json has them)."""
        if not isinstance(data, dict):
            return data
        control = data.get("control") or {}
        law = control.get("law", "licm") if isinstance(control, dict) else "licm"
        gains = data.get("gains", {})
        if law in LAW_GAINS and isinstance(gains, dict):
            # gains the scenario sets are taken as given: the law's degree bound is for its own picks
            chosen = "epsilon" in gains or "kappa" in gains
            bound = {"step_bound": 0.0 if chosen else LAW_STEP_BOUND[law]}
            data = {**data, "gains": {**LAW_GAINS[law], **bound, **gains}}
        return data

    @model_validator(mode="after")
    def _check_ids(self) -> Scenario:
        n = self.agents.n
        for f in self.faults:
            ids = list(f.agents) + [i for pair in f.links or [] for i in pair]
            if f.target is not None and f.target.isdigit():
                ids.append(int(f.target))
            bad = [i for i in ids if not 1 <= i <= n]
            if bad:
                raise ValueError(f"faults: agent ids {bad} are not in 1..{n}")
        return self

    @property
    def n(self) -> int:
        return self.agents.n


# ----------------------------------------------------------------------------------------------
# loading


def format_validation_error(err: ValidationError) -> str:
    """The first problem of a validation error as ``field.path: message``.

    An unknown key comes first: a misspelt ``[enviroment]`` also makes ``environment`` missing, and
    the key the user typed is the mistake (named with the known key it is closest to)."""
    import difflib

    errors = err.errors()
    first = min(errors, key=lambda e: e["type"] != "extra_forbidden")  # the first unknown key, else the first error
    loc = ".".join(str(p) for p in first["loc"])
    msg = first["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
        # a key that is missing beside it first (a misspelt required section), else any known key of its section
        missing = [str(e["loc"][-1]) for e in errors if e["type"] == "missing" and tuple(e["loc"][:-1]) == tuple(first["loc"][:-1])]
        typed = str(first["loc"][-1])
        close = difflib.get_close_matches(typed, missing, n=1, cutoff=0.6) or difflib.get_close_matches(
            typed, _known_keys(tuple(first["loc"][:-1])), n=1, cutoff=0.6)
        if close:
            msg += f" (did you mean {close[0]}?)"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{loc}: {msg}{more}" if loc else f"{msg}{more}"


def _known_keys(section: tuple[Any, ...]) -> list[str]:
    """The keys of the section at ``section`` (a validation error's location without its last key:
    ``("gains",)``, ``("faults", 0)``); [] where that is not a section."""
    import typing

    model: Any = Scenario
    for part in section:
        if isinstance(part, int):
            continue  # an index into a list of sections ([[faults]])
        field = model.model_fields.get(part) if isinstance(model, type) and issubclass(model, BaseModel) else None
        if field is None:
            return []
        model = field.annotation
        if typing.get_origin(model) is list:
            model = typing.get_args(model)[0]
    return list(model.model_fields) if isinstance(model, type) and issubclass(model, BaseModel) else []


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``key.path=value``; the value is read as TOML (numbers, booleans, arrays) or a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key.path=value")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"--set {text!r}: empty key")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with every ``key.path=value`` override set."""
    merged = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = merged
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {text!r}: {part} is not a section")
            node = child
        node[path[-1]] = value
    return merged


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file, turning every failure into a one-line :class:`ConfigError`."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None


def validate(data: dict[str, Any], source: str = "config") -> Scenario:
    """Validate a raw mapping into a :class:`Scenario`, or raise a one-line :class:`ConfigError`."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: {format_validation_error(err)}") from None


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The resolved scenario as plain JSON-able data (what run directories store)."""
    return scenario.model_dump(mode="json")


def read_json(path: Path) -> dict[str, Any]:
    """Read a JSON scenario (e.g. a run's scenario.json); failures become a one-line :class:`ConfigError`."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a scenario is a JSON object")
    return data


def load_json(path: Path) -> Scenario:
    """Load a resolved scenario written by :func:`scenario_to_dict` (e.g. a run's scenario.json)."""
    return validate(read_json(path), str(path))

