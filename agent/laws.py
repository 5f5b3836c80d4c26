"""Control laws as plugins: the interface every law implements, the registry that finds them.

A law is a class (docs/laws.md).  The scenario names it in ``control.law``: a built-in name
(``licm``, ``paper``), a name an installed package registers under the entry-point group
``licm_swarm.laws``, or ``package.module:Name``.  Its parameters come from ``[control.params]``,
validated by the law's own pydantic model ``Params``.

Each tick a law gets one :class:`AgentView` per agent (what that agent knows, received
information only) and its own state for that agent, and returns the command and the new state
(:meth:`Law.command`).  A law may also offer the batched form :meth:`Law.commands`, which the
in-process engine then calls once for all agents; the agent process always calls the per-agent
form.  The built-in laws are written against this same interface: their per-agent form is
:func:`licm_swarm.agent.control.one_agent_command`, their batched form
:func:`licm_swarm.agent.control.licm_commands`, bit-identical.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import sys
from dataclasses import dataclass
from importlib import metadata
from typing import Any, ClassVar, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from licm_swarm.agent.control import ControlInputs, LawParams, SrmOne, SrmState, licm_commands, one_agent_command

ENTRY_POINT_GROUP = "licm_swarm.laws"
BUILTIN = ("licm", "paper")


class LawError(ValueError):
    """A law that cannot be found or loaded, or parameters it refuses: one line for the user."""


class LawFailure(RuntimeError):
    """A law that misbehaved at run time (raised, returned NaN/inf or the wrong shape)."""

    def __init__(self, agent: int | None, law: str, tick: int, problem: str) -> None:
        self.agent, self.law, self.tick, self.problem = agent, law, tick, problem
        # agent None: a batched call that failed as a whole (no one agent to blame)
        who = f"agent {agent}" if agent is not None else "all agents (batched)"
        super().__init__(f"{who}: law {law!r} failed at tick {tick}: {problem}")


class NoParams(BaseModel):
    """The parameters of a law that takes none (``[control.params]`` must stay empty)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class AgentView(NamedTuple):
    """What one agent knows at one tick (received information only); ids are 1-based.

    Rows of ``nbr``, ``nbr_ids``, ``nbr_ticks`` belong together and are ordered by id; so are
    ``agents`` and ``agent_ids``.
    """

    agent: int  # this agent's id
    tick: int
    q: tuple[float, float]  # own position (localisation)
    is_leader: bool  # whether this agent leads now (after a failover too)
    target: tuple[float, float]  # the formation's target
    nbr: list[tuple[float, float, float, float]]  # consensus neighbours heard: (x_j, y_j, dx_j - dx_i, dy_j - dy_i)
    nbr_ids: list[int]
    nbr_ticks: list[int]  # the tick each of those poses belongs to (= tick unless late or lost)
    obstacles: list[tuple[float, float]]  # sensed obstacles and bodies of dead agents, (x, y)
    agents: list[tuple[float, float]]  # the newest delivered pose of every other agent heard, (x, y)
    agent_ids: list[int]
    velocities: list[tuple[float, float]]  # licm only: neighbours' estimated velocities; empty for other laws
    degree: int  # number of formation neighbours (heard or not)
    offset: tuple[float, float]  # own desired offset d_i from the leader
    adjacency: tuple[int, ...]  # ids of the formation neighbours (this agent's adjacency row)


class Command(NamedTuple):
    """What :meth:`Law.command` returns: the velocity command (metres per tick, saturated to
    ``v_max`` by the physics anyway), the state to get back next tick, and two flags the
    telemetry records (the built-in laws' SRM; other laws may leave them False)."""

    u: tuple[float, float]
    state: Any = None
    srm_active: bool = False
    triggered: bool = False


@dataclass(frozen=True)
class BatchCommand:
    """What :meth:`Law.commands` returns for B agents: ``u`` (B, 2), the state, (B,) flags."""

    u: np.ndarray
    state: Any
    srm_active: np.ndarray
    triggered: np.ndarray


class Law:
    """The base of every law.  Subclasses set ``summary`` (one line) and, with parameters,
    ``Params`` (a pydantic model); they implement :meth:`command` and may implement
    :meth:`initial_state` and the batched :meth:`commands`.

    ``params`` is the validated ``[control.params]``, ``gains`` the scenario's gains and limits
    (:class:`licm_swarm.agent.control.LawParams`: ``v_max``, ``dt``, ``rho_m``, ``k_r``, ...).
    """

    summary: ClassVar[str] = ""
    Params: ClassVar[type[BaseModel]] = NoParams
    batched: ClassVar[bool] = False  # True: the engine calls commands() once per tick

    def __init__(self, params: BaseModel, gains: LawParams) -> None:
        self.params = params
        self.gains = gains

    def initial_state(self, agent: int) -> Any:
        """The state agent ``agent`` (1-based) starts with."""
        return None

    def command(self, view: AgentView, state: Any) -> Command | tuple[tuple[float, float], Any]:
        """One agent's command at one tick: :class:`Command`, or ``(u, state)``."""
        raise NotImplementedError

    def commands(self, inputs: ControlInputs, state: Any) -> BatchCommand:
        """The batched form (optional; only called when ``batched`` is True)."""
        raise NotImplementedError

    def initial_batch_state(self, n: int) -> Any:
        """The state :meth:`commands` starts with (batched laws only)."""
        raise NotImplementedError


class _Builtin(Law):
    """``licm`` and ``paper``: :mod:`licm_swarm.agent.control`'s functions behind the interface,
    their arithmetic untouched.  Their parameters are the scenario's ``gains``, ``srm`` and
    ``control`` sections, so ``[control.params]`` stays empty."""

    batched = True
    arithmetic: ClassVar[str] = "licm"  # which of the two control.py computes (it reads LawParams.law)

    def __init__(self, params: BaseModel, gains: LawParams) -> None:
        # by the class, not the scenario's name for it: a subclass registered under another name
        # (or made per-agent only, as a test does) computes the same law
        super().__init__(params, gains if gains.law == self.arithmetic else dataclasses.replace(gains, law=self.arithmetic))

    def initial_state(self, agent: int) -> SrmOne:
        return SrmOne()

    def command(self, view: AgentView, state: SrmOne) -> Command:
        out = one_agent_command(view.q, view.is_leader, view.target, view.nbr, view.obstacles, view.agents, state, self.gains,
                                view.velocities, view.degree)
        return Command(out.u, out.srm, out.srm_active, out.triggered)

    def initial_batch_state(self, n: int) -> SrmState:
        return SrmState.initial(n)

    def commands(self, inputs: ControlInputs, state: SrmState) -> BatchCommand:
        out = licm_commands(inputs, state, self.gains)
        return BatchCommand(out.u, out.srm, out.srm_active, out.triggered)


class LicmLaw(_Builtin):
    summary = "LICM with SRM-APF and this project's departures (bounded leader goal, velocity feed-forward, goal clear of bodies)"


class PaperLaw(_Builtin):
    arithmetic = "paper"
    summary = "the paper's equations (13, 15, 16) literally: leader-follower consensus with APF and the stress response"


_BUILTIN_CLASSES: dict[str, type[Law]] = {"licm": LicmLaw, "paper": PaperLaw}


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _check_class(obj: object, spec: str) -> type[Law]:
    if not (isinstance(obj, type) and issubclass(obj, Law)):
        raise LawError(f"law {spec!r} is not a subclass of licm_swarm.agent.laws.Law")
    if not (isinstance(obj.Params, type) and issubclass(obj.Params, BaseModel)):
        raise LawError(f"law {spec!r}: Params must be a pydantic model")
    return obj


def resolve(spec: str) -> type[Law]:
    """The law class ``spec`` names, or :class:`LawError` (one line)."""
    if spec in _BUILTIN_CLASSES:
        return _BUILTIN_CLASSES[spec]
    if ":" not in spec:
        eps = _entry_points()
        if spec in eps:
            try:
                return _check_class(eps[spec].load(), spec)
            except LawError:
                raise
            except Exception as exc:  # a broken plugin package: said in one line
                raise LawError(f"law {spec!r} (entry point {eps[spec].value}) cannot be loaded: {type(exc).__name__}: {exc}") from None
        known = ", ".join([*BUILTIN, *sorted(eps)])
        raise LawError(f"unknown law {spec!r}: use one of {known}, or package.module:Name")
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise LawError(f"law {spec!r}: expected package.module:Name")
    here = os.getcwd()
    if here not in sys.path and "" not in sys.path:
        # a module next to the run, as `python -m` would find it (the `licm-swarm` script alone
        # does not look there); appended, so that it never shadows an installed module
        sys.path.append(here)
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # not found, or its import failed
        raise LawError(f"law {spec!r}: cannot import {module_name}: {type(exc).__name__}: {exc}") from None
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise LawError(f"law {spec!r}: {module_name} has no {attr}")
        obj = getattr(obj, part)
    return _check_class(obj, spec)


def validate_params(spec: str, params: dict[str, Any]) -> dict[str, Any]:
    """``[control.params]`` validated by the law's model, as plain JSON data (defaults filled in)."""
    cls = resolve(spec)
    try:
        model = cls.Params.model_validate(params)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        msg = "unknown parameter" if first["type"] == "extra_forbidden" else first["msg"]
        raise LawError(f"control.params.{loc}: {msg} (law {spec!r})" if loc else f"control.params: {msg} (law {spec!r})") from None
    return model.model_dump(mode="json")


def available() -> list[tuple[str, str]]:
    """(name, one-line summary) of every law available here: the built-in ones, then entry points."""
    rows = [(name, cls.summary) for name, cls in _BUILTIN_CLASSES.items()]
    for name, ep in sorted(_entry_points().items()):
        try:
            rows.append((name, _check_class(ep.load(), name).summary or ep.value))
        except Exception as exc:  # listed all the same: the user sees why it cannot be used
            rows.append((name, f"(cannot be loaded: {type(exc).__name__}: {exc})"))
    return rows


def build(spec: str, params: dict[str, Any], gains: LawParams, agent: int | None = None) -> Law:
    """An instance of the law ``spec`` with its (already validated) parameters; a constructor that
    raises is a :class:`LawFailure` at tick 0 (of ``agent``, or of the engine's one instance)."""
    cls = resolve(spec)
    try:
        return cls(cls.Params.model_validate(params), gains)
    except Exception as exc:  # the author's constructor: reported as any other failure of the law
        raise LawFailure(agent, spec, 0, f"could not be built: {type(exc).__name__}: {exc}") from None


def first_state(law: Law, name: str, agents: list[int], batched: bool) -> Any:
    """The state the law starts with: ``initial_batch_state(n)`` (``batched``) or the list of each
    agent's ``initial_state``, or for one agent process (one id, not batched) that agent's own."""
    try:
        if batched:
            return law.initial_batch_state(len(agents))
        states = [law.initial_state(a) for a in agents]
    except Exception as exc:
        raise LawFailure(agents[0] if len(agents) == 1 else None, name, 0,
                         f"initial state: raised {type(exc).__name__}: {exc}") from None
    return states


def checked(law: str, agent: int, tick: int, out: Any) -> Command:
    """A law's per-agent answer as a :class:`Command` with a finite 2-vector, or :class:`LawFailure`."""
    if type(out) is Command:  # the usual answer, checked in a few operations (every agent, every tick)
        u = out.u
        if type(u) is tuple and len(u) == 2:
            ux, uy = u
            # x - x is 0.0 for every finite float, NaN for NaN and infinity
            if type(ux) is float and type(uy) is float and ux - ux == 0.0 and uy - uy == 0.0:
                return out
    if isinstance(out, Command):
        cmd = out
    elif isinstance(out, tuple) and len(out) == 2:
        cmd = Command(out[0], out[1])
    else:
        raise LawFailure(agent, law, tick, f"returned {type(out).__name__}, not a Command or (u, state)")
    u = cmd.u
    try:
        ux, uy = (float(v) for v in u)
    except (TypeError, ValueError):
        raise LawFailure(agent, law, tick, f"command {u!r} is not a pair of numbers") from None
    if not (math.isfinite(ux) and math.isfinite(uy)):
        raise LawFailure(agent, law, tick, f"command ({ux}, {uy}) is not finite")
    if type(u) is not tuple or type(u[0]) is not float or type(u[1]) is not float:
        cmd = cmd._replace(u=(ux, uy))
    return cmd


def call(law: Law, name: str, view: AgentView, state: Any) -> Command:
    """:meth:`Law.command` with every way it can misbehave turned into :class:`LawFailure`."""
    try:
        out = law.command(view, state)
    except Exception as exc:  # the law's own bug: reported, never a traceback
        raise LawFailure(view.agent, name, view.tick, f"raised {type(exc).__name__}: {exc}") from None
    return checked(name, view.agent, view.tick, out)


def check_batch(name: str, tick: int, n: int, out: Any) -> BatchCommand:
    """A batched answer with finite (n, 2) commands, or :class:`LawFailure` naming the first agent at fault."""
    if not isinstance(out, BatchCommand):
        raise LawFailure(None, name, tick, f"commands() returned {type(out).__name__}, not a BatchCommand")
    u = np.asarray(out.u)
    if u.shape != (n, 2):
        raise LawFailure(None, name, tick, f"commands() returned shape {u.shape}, not ({n}, 2)")
    bad = ~np.isfinite(u).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise LawFailure(i + 1, name, tick, f"command {tuple(u[i].tolist())} is not finite")
    return out
