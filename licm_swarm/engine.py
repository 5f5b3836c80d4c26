"""The in-process engine: all agents in one process, vectorised, with the ideal channel.

It calls the scenario's law (:mod:`licm_swarm.agent.laws`): its batched form once for all agents
when it has one (the built-in laws: :func:`licm_swarm.agent.control.licm_commands`, bit-identical
to the per-agent form agent processes call), else its per-agent form agent by agent, with the
information an agent would have
under the ideal channel of the emulator: at tick ``k`` every live agent within ``rho_com`` has
delivered its tick-``k`` pose, and the world reports the obstacles within ``sensing_range``.
Rows are ordered by (agent, other id) as in an agent process, so the lockstep emulator and this
engine produce the same trajectory.  Neighbour and obstacle queries use k-d trees (O(N log N)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from licm_swarm import geometry
from licm_swarm.agent import laws
from licm_swarm.agent.control import ControlInputs, LawParams
from licm_swarm.config import Scenario
from licm_swarm.formation import Formation
from licm_swarm.geometry import leader_goal, stop_reached, stop_rule, update_heading
from licm_swarm.world import physics

__all__ = ["Engine", "EngineResult", "TickRecord", "VelocityHistory", "ideal_inputs", "leader_goal", "run",
           "steps_per_second", "stop_reached", "update_heading"]  # the stop rule and headings: licm_swarm.geometry

# k-d tree queries use a slightly larger radius; the exact test is the control law's own.
_QUERY_SLACK = 1.0 + 1e-9


def _sorted_pairs(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((j, i))
    return i[order], j[order]


class VelocityHistory:
    """What the ideal channel delivered on each graph edge over the last ticks, for the ``licm``
    law's velocity estimates: the engine's copy of an agent's per-sender broadcast history
    (:func:`licm_swarm.agent.control.velocity_estimate`), one row per directed edge."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.q: list[np.ndarray] = []  # poses of the last window + 1 ticks, oldest first
        self.delivered: list[np.ndarray] = []  # (E,) per tick: edge e carried j's pose to i

    def push(self, q: np.ndarray, delivered: np.ndarray) -> None:
        self.q.append(q)
        self.delivered.append(delivered)
        if len(self.q) > self.window + 1:
            del self.q[0], self.delivered[0]

    def estimates(self, rows: np.ndarray, ej: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """For the consensus rows delivered at the newest tick (edge indices ``rows``, senders
        ``ej``): which have an estimate, and the estimates ``(q_j(t1) - q_j(t0)) / ((t1 - t0) dt)``
        with ``t0`` the oldest delivery within the window."""
        k = len(self.q) - 1
        t0 = np.full(len(rows), -1, dtype=np.int64)
        for t in range(k - 1, -1, -1):  # newest to oldest: the last hit is the oldest delivery
            t0 = np.where(self.delivered[t][rows], t, t0)
        has = t0 >= 0
        if not has.any():
            return has, np.zeros((0, 2))
        q1 = self.q[k][ej[has]]
        q0 = np.stack(self.q)[t0[has], ej[has]]
        span = (k - t0[has]) * dt
        return has, (q1 - q0) / span[:, None]


def ideal_inputs(
    form: Formation,
    q: np.ndarray,
    alive: np.ndarray,
    leader: int,
    rho_com: float,
    sensing_range: float,
    params: LawParams,
    obstacle_tree: cKDTree | None,
    history: VelocityHistory | None = None,
    dt: float = 1.0,
    everything: bool = False,
) -> ControlInputs:
    """Control inputs of all N agents at one tick under the ideal channel.

    With ``history`` (the ``licm`` law) this tick's deliveries are pushed onto it and the
    neighbours' velocity estimates are added, as an agent process estimates them.  The other
    agents and obstacles are those the repulsion can reach (``rho_a``, ``rho_m``: the built-in
    laws' sums are the same with or without the rest); with ``everything`` every agent within
    radio range and every obstacle within sensing range, as an agent process is given them
    (a plugin law may use what lies beyond the built-in reach)."""
    n = form.n
    # consensus: graph edges whose ends are both alive and within radio range
    ei, ej = form.edge_i, form.edge_j
    keep = alive[ei] & alive[ej] & geometry.within_range(q[ei], q[ej], rho_com)
    rows = np.flatnonzero(keep)
    ei, ej = ei[keep], ej[keep]
    vel_owner, vel = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    if history is not None:
        history.push(q, keep)
        has, vel = history.estimates(rows, ej, dt)
        vel_owner = ei[has]
    # collision avoidance: every other live agent within rho_a (and within radio range)
    if n > 1:
        reach = rho_com if everything else min(params.rho_a, rho_com)
        pairs = cKDTree(q).query_pairs(reach * _QUERY_SLACK, output_type="ndarray")
    else:
        pairs = np.zeros((0, 2), dtype=np.int64)
    ai = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.int64)
    aj = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.int64)
    keep = alive[ai] & alive[aj] & geometry.within_range(q[ai], q[aj], rho_com)
    ai, aj = _sorted_pairs(ai[keep], aj[keep])
    # sensed obstacles within the repulsion's reach
    if obstacle_tree is not None:
        radius = (sensing_range if everything else min(params.rho_m, sensing_range)) * _QUERY_SLACK
        m = cKDTree(q).sparse_distance_matrix(obstacle_tree, radius, output_type="ndarray")
        oi, oj = _sorted_pairs(m["i"].astype(np.int64), m["j"].astype(np.int64))
        keep = alive[oi] & geometry.within_range(q[oi], form.obstacles[oj], sensing_range)
        oi, oj = oi[keep], oj[keep]
    else:
        oi = oj = np.zeros(0, dtype=np.int64)
    is_leader = np.zeros(n, dtype=bool)
    is_leader[leader] = True
    return ControlInputs(
        q=q,
        is_leader=is_leader,
        target=form.target,
        nbr_owner=ei,
        nbr_q=q[ej],
        nbr_offset_diff=form.offsets[ej] - form.offsets[ei],
        agent_owner=ai,
        agent_q=q[aj],
        obs_owner=oi,
        obs_q=form.obstacles[oj],
        vel_owner=vel_owner,
        vel=vel,
        degree=form.degree,
        nbr_id=ej,
        agent_id=aj,
    )


def agent_views(form: Formation, inputs: ControlInputs, alive: np.ndarray, tick: int) -> list[laws.AgentView | None]:
    """Each agent's :class:`licm_swarm.agent.laws.AgentView` of ``inputs`` (None for a dead
    agent), the rows in the batch's order - an agent process's order."""
    n = form.n
    cuts = [np.searchsorted(owner, np.arange(n + 1)) for owner in (inputs.nbr_owner, inputs.agent_owner, inputs.obs_owner)]
    nbr = [(x, y, dx, dy) for (x, y), (dx, dy) in zip(inputs.nbr_q.tolist(), inputs.nbr_offset_diff.tolist())]
    nbr_id = (inputs.nbr_id + 1).tolist()
    agent_q = [(x, y) for x, y in inputs.agent_q.tolist()]
    agent_id = (inputs.agent_id + 1).tolist()
    obs_q = [(x, y) for x, y in inputs.obs_q.tolist()]
    q = inputs.q.tolist()
    tx, ty = inputs.target.tolist()
    degree = form.degree.tolist()
    views: list[laws.AgentView | None] = []
    for i in range(n):
        if not alive[i]:
            views.append(None)
            continue
        (n0, n1), (a0, a1), (o0, o1) = ((int(c[i]), int(c[i + 1])) for c in cuts)
        ox, oy = form.offsets[i].tolist()
        views.append(laws.AgentView(
            i + 1, tick, (q[i][0], q[i][1]), bool(inputs.is_leader[i]), (tx, ty), nbr[n0:n1], nbr_id[n0:n1], [tick] * (n1 - n0),
            obs_q[o0:o1], agent_q[a0:a1], agent_id[a0:a1], [], degree[i], (ox, oy),
            tuple(j + 1 for j in form.neighbours[i])))
    return views


@dataclass
class TickRecord:
    """What one tick produced: poses at tick k and the commands applied from k to k+1."""

    tick: int
    q: np.ndarray
    u: np.ndarray
    heading: np.ndarray
    alive: np.ndarray
    srm_active: np.ndarray
    triggered: np.ndarray
    leader: int


@dataclass
class EngineResult:
    ticks: int
    reason: str  # "arrived" | "k_max" | "interrupted"
    q: np.ndarray  # final positions


class Engine:
    """Runs a scenario in one process; ``step`` advances all agents one tick."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.form = Formation.from_scenario(scenario)
        self.params = LawParams.from_scenario(scenario)
        self.obstacle_tree = cKDTree(self.form.obstacles) if len(self.form.obstacles) else None
        self.q = self.form.initial.copy()
        self.heading = self.form.initial_heading.copy()
        self.alive = np.ones(self.form.n, dtype=bool)
        self.tick = 0
        self.history = VelocityHistory(self.params.velocity_window) if self.params.feedforward else None
        control = scenario.control
        self.law_name = control.law
        self.law = laws.build(control.law, control.params, self.params)
        self.state = laws.first_state(self.law, self.law_name, list(range(1, self.form.n + 1)), self.law.batched)
        self.srm_active = np.zeros(self.form.n, dtype=bool)

    def _commands(self, inputs: ControlInputs) -> laws.BatchCommand:
        """The law's commands for this tick, batched or agent by agent; :class:`laws.LawFailure`
        when it misbehaves (raises, NaN/inf, the wrong shape)."""
        n, name = self.form.n, self.law_name
        if self.law.batched:
            try:
                out = self.law.commands(inputs, self.state)
            except Exception as exc:  # the law's bug, reported as the agent process reports it
                raise laws.LawFailure(None, name, self.tick, f"raised {type(exc).__name__}: {exc}") from None
            return laws.check_batch(name, self.tick, n, out)
        u = np.zeros((n, 2))
        active, triggered = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        state = list(self.state)
        for i, view in enumerate(agent_views(self.form, inputs, self.alive, self.tick)):
            if view is None:
                continue
            cmd = laws.call(self.law, name, view, state[i])
            u[i], state[i], active[i], triggered[i] = cmd.u, cmd.state, cmd.srm_active, cmd.triggered
        return laws.BatchCommand(u, state, active, triggered)

    def step(self) -> TickRecord:
        lim = self.scenario.limits
        inputs = ideal_inputs(
            self.form, self.q, self.alive, self.form.leader, lim.rho_com, lim.sensing_range, self.params, self.obstacle_tree,
            self.history, lim.dt, everything=not self.law.batched,
        )
        out = self._commands(inputs)
        u = np.where(self.alive[:, None], out.u, 0.0)
        self.heading = update_heading(self.heading, u)
        # recorded as applied, as the world records it: saturated to v_max by the physics (the
        # integration below saturates the command itself, as the world's does)
        applied = np.where(self.alive[:, None], geometry.saturate(u, lim.v_max), 0.0)
        record = TickRecord(self.tick, self.q, applied, self.heading, self.alive.copy(), out.srm_active, out.triggered, self.form.leader)
        self.state, self.srm_active = out.state, out.srm_active
        self.q = physics.step(self.q, u, lim.dt, lim.v_max, self.alive)
        self.tick += 1
        return record

    def done(self) -> str | None:
        """Why the run should stop now, or None."""
        stop = self.scenario.stop
        if stop_rule(self.scenario, self.form, self.q, self.alive, self.form.leader):
            return "arrived"
        if self.tick >= stop.k_max:
            return "k_max"
        return None

    def final_record(self) -> TickRecord:
        n = self.form.n
        return TickRecord(
            self.tick, self.q, np.zeros((n, 2)), self.heading, self.alive.copy(), self.srm_active, np.zeros(n, dtype=bool),
            self.form.leader,
        )


def run(scenario: Scenario, on_tick: Callable[[TickRecord], None] | None = None,
        should_stop: Callable[[], bool] | None = None) -> EngineResult:
    """Run to arrival or ``k_max``; ``on_tick`` sees every tick including the final pose."""
    engine = Engine(scenario)
    reason = None
    while reason is None:
        if should_stop is not None and should_stop():
            reason = "interrupted"
            break
        record = engine.step()
        if on_tick is not None:
            on_tick(record)
        reason = engine.done()
    if on_tick is not None:
        on_tick(engine.final_record())
    return EngineResult(engine.tick, reason, engine.q)


def steps_per_second(scenario: Scenario, steps: int) -> float:
    """Time ``steps`` engine steps (no recording) and return steps per second."""
    import time

    engine = Engine(scenario)
    engine.step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        engine.step()
    elapsed = time.perf_counter() - t0
    return steps / elapsed if elapsed > 0 else math.inf
