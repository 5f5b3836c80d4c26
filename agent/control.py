"""The LICM control law with SRM-APF, as pure numpy functions (no I/O, no transport).

Every function works on a *batch* of ``B`` agents so that the in-process engine calls it once for
all ``N`` agents while an agent process calls it with ``B = 1``.  Interactions are edge lists:
an ``owner`` array says which agent of the batch each row belongs to, and per-agent sums are
taken with :func:`scatter_sum`, which adds rows strictly in their order.  Both callers order rows
by (owner, other id), so an agent process and the engine add the same numbers in the same order
and produce bit-identical commands.

Units: positions in metres (the paper's unit-less plane), commands in metres per tick of
length ``dt``; forces are commands before saturation.

Equations (paper numbering): attraction (5), repulsion (7) summed over sources (14), the stress
response (9), the consensus formation term (12), the leader's command (13, 15) and the
follower's command (16).

Two laws share these terms (``LawParams.law``):

- ``"paper"``: the paper's equations literally, one saturation of the summed command;
- ``"licm"`` (default): the same terms with three departures that keep the formation in shape on
  the way (each measured in docs/law.md and docs/graphs.md): the leader's goal term is bounded to ``leader_speed``
  *before* its neighbour term ``kappa c_N`` is added, so the leader really waits for its
  neighbours and the followers keep spare speed; followers add the mean velocity of their
  neighbours, estimated from consecutive received broadcasts (velocity feed-forward, the classic
  remedy for the lag of proportional consensus behind a moving leader); and the leader heads for
  the nearest point of the target clear of every sensed obstacle or body by ``rho_m``
  (:func:`clear_goal`), so a wreck on the target does not leave the survivors chattering.
  Two more, for delay and loss, shape what the law is given (``agent/node.py``, ``inputs``): a
  late neighbour's pose is extrapolated by its estimated velocity, and the leader's ``c_N`` sums
  only the neighbours heard at this tick.  Under the ideal channel both change nothing, so the
  engine (which models no delay) needs neither.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from licm_swarm.geometry import clear_goal, norm2, saturate, saturate_one
from licm_swarm.geometry import norm_one as _norm

if TYPE_CHECKING:  # the law takes the scenario's numbers; it imports nothing of the configuration
    from licm_swarm.config import Scenario

FloatArray = np.ndarray

LAWS = ("licm", "paper")  # the built-in laws; agent/laws.py registers them with any others


@dataclass(frozen=True)
class LawParams:
    """Gains and limits of the control law, validated once.

    Attributes mirror :class:`licm_swarm.config.GainsConfig` / ``SrmConfig``; see there.
    """

    epsilon: float
    gamma: float
    kappa: float
    mu: float
    k_r: float
    rho_m: float
    rho_a: float
    v_max: float
    srm_enabled: bool = True
    srm_magnitude: float = 0.5
    srm_force_ratio: float = 0.1
    srm_min_goal_force: float = 1e-3
    srm_window: int = 3
    srm_hold: int = 15
    srm_stall_window: int = 20
    srm_stall_distance: float = 0.05
    srm_stall_goal_force: float = 0.05
    law: str = "licm"
    leader_speed: float = 0.06
    velocity_window: int = 2
    feedforward_gain: float = 0.95
    step_bound: float = 0.0
    dt: float = 1.0

    def __post_init__(self) -> None:
        for name in ("epsilon", "gamma", "rho_m", "rho_a", "v_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("kappa", "mu", "k_r", "srm_min_goal_force"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.srm_magnitude < 1:
            raise ValueError(f"srm_magnitude must be in (0, 1), got {self.srm_magnitude}")
        if self.srm_window < 1 or self.srm_hold < 1 or self.srm_stall_window < 1:
            raise ValueError("srm_window, srm_hold and srm_stall_window must be >= 1")
        if not (self.srm_stall_distance >= 0 and self.srm_stall_goal_force >= 0):
            raise ValueError("srm_stall_distance and srm_stall_goal_force must be >= 0")
        if not self.law:  # which laws exist is the registry's business (agent/laws.py)
            raise ValueError("law must be named")
        if not 0 <= self.step_bound < 2 or not self.dt > 0:
            raise ValueError(f"step_bound must be in [0, 2) and dt > 0, got {self.step_bound}, {self.dt}")
        if not self.leader_speed > 0 or self.velocity_window < 0 or not 0 <= self.feedforward_gain <= 1:
            raise ValueError("leader_speed must be > 0, velocity_window >= 0 and feedforward_gain in [0, 1]")

    @property
    def feedforward(self) -> bool:
        """Whether followers add their neighbours' estimated velocity (the ``licm`` law; a window of 0 turns it off)."""
        return self.law == "licm" and self.velocity_window > 0 and self.feedforward_gain > 0

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> LawParams:
        g, s, c = scenario.gains, scenario.srm, scenario.control
        return cls(
            epsilon=g.epsilon,
            gamma=g.gamma,
            kappa=g.kappa,
            mu=g.mu,
            k_r=g.k_r,
            rho_m=g.rho_m,
            rho_a=g.rho_a,
            v_max=scenario.limits.v_max,
            srm_enabled=s.enabled,
            srm_magnitude=s.magnitude,
            srm_force_ratio=s.force_ratio,
            srm_min_goal_force=s.min_goal_force,
            srm_window=s.window,
            srm_hold=s.hold,
            srm_stall_window=s.stall_window,
            srm_stall_distance=s.stall_distance,
            srm_stall_goal_force=s.stall_goal_force,
            law=c.law,
            leader_speed=c.leader_speed,
            velocity_window=c.velocity_window,
            feedforward_gain=c.feedforward_gain,
            step_bound=g.step_bound,
            dt=scenario.limits.dt,
        )

    def consensus_gain(self, leader: bool, degree: int) -> float:
        """The consensus gain of an agent with ``degree`` formation neighbours: ``kappa`` (leader) or
        ``epsilon``, capped at ``step_bound / (degree dt)`` when a bound is set, so that every row of
        the consensus step ``x+ = (I - dt K L) x`` has ``dt k_i d_i <= step_bound < 2`` (docs/graphs.md)."""
        gain = self.kappa if leader else self.epsilon
        if self.step_bound > 0 and degree > 0:
            return min(gain, self.step_bound / (degree * self.dt))
        return gain


def scatter_sum(n: int, owner: np.ndarray, rows: FloatArray) -> FloatArray:
    """Sum ``rows`` (E, 2) into ``n`` agents by ``owner`` (E,), adding strictly in row order.

    ``np.bincount`` accumulates sequentially, so the result for one agent depends only on the
    order of its own rows - the property that makes batch and single-agent calls identical.
    """
    if len(owner) == 0:
        return np.zeros((n, 2))
    return np.stack(
        [np.bincount(owner, weights=rows[:, 0], minlength=n), np.bincount(owner, weights=rows[:, 1], minlength=n)],
        axis=1,
    )


def attraction(q: FloatArray, target: FloatArray, gamma: float) -> FloatArray:
    """Attractive APF force toward the target, eq. (5): ``gamma * (q_t - q)``.

    Parameters
    ----------
    q : (B, 2) positions. target : (2,) target position. gamma : gain (1/tick).

    Returns
    -------
    (B, 2) force, magnitude ``gamma * rho_t``.
    """
    return gamma * (np.asarray(target, dtype=float)[None, :] - q)


def consensus(n: int, owner: np.ndarray, q_self: FloatArray, q_other: FloatArray, offset_diff: FloatArray) -> FloatArray:
    """Consensus formation term, eq. (12): ``c_i = sum_j a_ij ((q_j - q_i) - (d_j - d_i))``.

    Parameters
    ----------
    n : batch size B. owner : (E,) batch index of agent i of each edge.
    q_self : (E, 2) q_i per edge. q_other : (E, 2) received q_j per edge.
    offset_diff : (E, 2) ``d_j - d_i`` per edge.

    Returns
    -------
    (B, 2); zero for an agent whose neighbours all sit at their desired offsets.
    """
    return scatter_sum(n, owner, (q_other - q_self) - offset_diff)


def repulsion(n: int, owner: np.ndarray, q_self: FloatArray, q_source: FloatArray, action_range: float, k_r: float) -> FloatArray:
    """Repulsive APF force summed over sources, eq. (7) and (14).

    ``k_r (1/rho - 1/rho_m) (1/rho^2) grad(rho)`` for each source within ``action_range``
    (``rho <= rho_m``), zero beyond it; ``grad(rho)`` is the unit vector from the source to the agent.

    Parameters
    ----------
    n : batch size B. owner : (E,) batch index of the agent each source acts on.
    q_self : (E, 2) agent position per row. q_source : (E, 2) obstacle / other agent position.
    action_range : rho_m (obstacles) or rho_a (agents). k_r : gain.

    Returns
    -------
    (B, 2) force pointing away from the sources.
    """
    away = q_self - q_source
    rho = norm2(away)
    active = (rho <= action_range) & (rho > 0.0)
    rho_safe = np.where(active, rho, 1.0)
    magnitude = np.where(active, k_r * (1.0 / rho_safe - 1.0 / action_range) / (rho_safe * rho_safe), 0.0)
    return scatter_sum(n, owner, away * (magnitude / rho_safe)[:, None])


def velocity_estimate(history: list[tuple[int, float, float]], window: int, dt: float) -> tuple[float, float] | None:
    """A neighbour's velocity from its received broadcasts, ``(q(t1) - q(t0)) / ((t1 - t0) dt)``.

    ``history`` holds ``(tick, x, y)`` of the received broadcasts of one sender in ascending tick
    order; ``t1`` is the newest, ``t0`` the oldest with ``t1 - window <= t0 < t1``.  None when no
    such pair exists (a single broadcast, or a gap longer than the window): under loss and delay
    the estimate degrades as honestly as the poses it comes from.
    """
    if len(history) < 2:
        return None
    t1, x1, y1 = history[-1]
    for t0, x0, y0 in history:
        if t1 - window <= t0 < t1:
            span = (t1 - t0) * dt
            return ((x1 - x0) / span, (y1 - y0) / span)
    return None


NEVER = 1 << 40  # SrmState.since of an agent that never triggered


def repeat_ticks(params: LawParams) -> int:
    """A trigger this many ticks or fewer after the agent's last one is a repeat: the first kick did not get it out."""
    return 2 * (params.srm_stall_window + params.srm_hold)


def gentle_share(params: LawParams) -> float:
    """The share of |Gamma| a ``licm`` follower's first kick has: its detour no faster than the leader's bounded speed."""
    return min(1.0, params.leader_speed / params.srm_magnitude)


@dataclass(frozen=True)
class SrmState:
    """Per-agent memory of the stress response mechanism (all arrays of length B).

    stuck: consecutive ticks the force condition (resultant ~ 0) has held.
    hold: ticks of Gamma left (> 0 means SRM active).
    direction: (B, 2) unit direction of Gamma chosen when it triggered.
    anchor: (B, 2) position at the start of the current progress window; age: ticks since then.
    repelled: (B,) whether repulsion acted at any tick of the current progress window.
    since: (B,) ticks since the agent's last trigger (a trigger soon after another is a repeat).
    """

    stuck: np.ndarray
    hold: np.ndarray
    direction: FloatArray
    anchor: FloatArray
    age: np.ndarray
    repelled: np.ndarray
    since: np.ndarray

    @classmethod
    def initial(cls, n: int, q: FloatArray | None = None) -> SrmState:
        anchor = np.zeros((n, 2)) if q is None else np.array(q, dtype=float)
        age = np.full(n, -1 if q is None else 0, dtype=np.int64)  # -1: anchor not set yet
        return cls(np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros((n, 2)), anchor, age, np.zeros(n, dtype=bool),
                   np.full(n, NEVER, dtype=np.int64))

    def take(self, index: np.ndarray) -> SrmState:
        return SrmState(self.stuck[index], self.hold[index], self.direction[index], self.anchor[index], self.age[index],
                        self.repelled[index], self.since[index])


def local_minimum(goal: FloatArray, repulsive: FloatArray, params: LawParams) -> np.ndarray:
    """The LMP condition of eq. (9): the resultant nearly cancels while far from the goal.

    True where repulsion acts, the goal force exceeds ``srm_min_goal_force`` (not at the goal)
    and ``|goal + repulsive| < srm_force_ratio * |goal|``.
    """
    goal_norm = norm2(goal)
    return (
        (norm2(repulsive) > 0.0)
        & (goal_norm > params.srm_min_goal_force)
        & (norm2(goal + repulsive) < params.srm_force_ratio * goal_norm)
    )


def stress_response(
    q: FloatArray, goal: FloatArray, repulsive: FloatArray, state: SrmState, params: LawParams, gentle: np.ndarray | None = None
) -> tuple[FloatArray, SrmState, np.ndarray]:
    """SRM, eq. (9): Gamma while a local minimum persists, with hysteresis.

    Two detectors, either triggers:

    - force: the LMP condition (:func:`local_minimum`) holds ``srm_window`` ticks in a row;
    - stall: over a window of ``srm_stall_window`` ticks the agent moved less than
      ``srm_stall_distance`` (net), repulsion acted at some tick of it, and at the window's end
      the goal force is above ``srm_stall_goal_force`` - this catches the period-2 oscillation that a discrete-time APF
      falls into in front of an obstacle, where the resultant never gets small.

    Gamma then stays on for ``srm_hold`` ticks in a fixed direction - the goal force turned +90
    degrees, which breaks the symmetry of a collinear attraction/repulsion pair.  Agents marked
    ``gentle`` (the ``licm`` law's followers) kick with :func:`gentle_share` of |Gamma| at a first
    trigger, and in full at a repeat (:func:`repeat_ticks`): a detour at full speed takes a follower
    far out of its place, but a tight spot needs the full kick.  ``direction`` holds Gamma's
    direction times that share.

    Returns
    -------
    gamma : (B, 2) the Gamma term (zero where inactive).
    state : the updated :class:`SrmState`.
    triggered : (B,) True where SRM switched on at this tick (counted as a trigger).
    """
    n = len(goal)
    if not params.srm_enabled:
        return np.zeros((n, 2)), state, np.zeros(n, dtype=bool)
    goal_norm = norm2(goal)
    stuck = np.where(local_minimum(goal, repulsive, params), state.stuck + 1, 0)
    # progress window
    fresh = state.age < 0
    anchor = np.where(fresh[:, None], q, state.anchor)
    age = np.where(fresh, 0, state.age + 1)
    repelled = np.where(fresh, False, state.repelled) | (norm2(repulsive) > 0.0)
    window_end = age >= params.srm_stall_window
    stalled = (
        window_end
        & repelled
        & (goal_norm > params.srm_stall_goal_force)
        & (norm2(q - anchor) < params.srm_stall_distance)
    )
    anchor = np.where(window_end[:, None], q, anchor)
    age = np.where(window_end, 0, age)
    repelled = np.where(window_end, False, repelled)
    hold = np.maximum(state.hold - 1, 0)
    triggered = ((stuck >= params.srm_window) | stalled) & (hold == 0)
    perpendicular = np.stack([-goal[:, 1], goal[:, 0]], axis=1) / np.where(goal_norm > 0, goal_norm, 1.0)[:, None]
    if gentle is not None:
        first = gentle & (state.since >= repeat_ticks(params))
        perpendicular = np.where(first[:, None], perpendicular * gentle_share(params), perpendicular)
    direction = np.where(triggered[:, None], perpendicular, state.direction)
    hold = np.where(triggered, params.srm_hold, hold)
    stuck = np.where(triggered, 0, stuck)
    since = np.where(triggered, 0, np.minimum(state.since + 1, NEVER))
    active = hold > 0
    gamma = np.where(active[:, None], params.srm_magnitude * direction, 0.0)
    return gamma, SrmState(stuck, hold, direction, anchor, age, repelled, since), triggered


@dataclass(frozen=True)
class ControlInputs:
    """What a batch of B agents knows at one tick (received information only).

    q : (B, 2) own positions (localisation).  is_leader : (B,) bool.  target : (2,).
    nbr_owner, nbr_q, nbr_offset_diff : consensus neighbours, rows ordered by (owner, id):
        (E,) batch index, (E, 2) received q_j, (E, 2) d_j - d_i.
    agent_owner, agent_q : (P,), (P, 2) received poses of other agents (collision avoidance).
    obs_owner, obs_q : (M,), (M, 2) sensed obstacles (and bodies of dead agents).
    vel_owner, vel : (V,), (V, 2) velocity estimates of consensus neighbours (the ``licm`` law's
        feed-forward), rows ordered by (owner, id); neighbours without an estimate have no row.
    degree : (B,) number of formation neighbours of each agent (heard or not): the consensus
        gains' degree bound (:meth:`LawParams.consensus_gain`); None: no agent's gain is capped.
    nbr_id, agent_id : (E,), (P,) the 0-based id of the other agent of each row (the engine fills
        them; the built-in laws do not read them).
    """

    q: FloatArray
    is_leader: np.ndarray
    target: FloatArray
    nbr_owner: np.ndarray
    nbr_q: FloatArray
    nbr_offset_diff: FloatArray
    agent_owner: np.ndarray
    agent_q: FloatArray
    obs_owner: np.ndarray
    obs_q: FloatArray
    vel_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    vel: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    degree: np.ndarray | None = None
    # ids (0-based) of the other end of each nbr / agent row: what plugin laws are told (agent/laws.py)
    nbr_id: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    agent_id: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def consensus_gains(inputs: ControlInputs, params: LawParams) -> tuple[np.ndarray, np.ndarray]:
    """(B,) follower and leader consensus gains of each agent of the batch (:meth:`LawParams.consensus_gain`)."""
    n = len(inputs.q)
    if inputs.degree is None or params.step_bound <= 0:
        return np.full(n, params.epsilon), np.full(n, params.kappa)
    # consensus_gain's arithmetic for the whole batch at once (the same IEEE operations, the same bits)
    degree = inputs.degree
    cap = np.where(degree > 0, params.step_bound / (np.maximum(degree, 1) * params.dt), np.inf)
    return np.minimum(params.epsilon, cap), np.minimum(params.kappa, cap)


@dataclass(frozen=True)
class ControlOutputs:
    """u : (B, 2) saturated commands.  srm : new state.  triggered / srm_active : (B,) bool.
    goal, repulsive : (B, 2) the two force terms (for logging)."""

    u: FloatArray
    srm: SrmState
    triggered: np.ndarray
    srm_active: np.ndarray
    goal: FloatArray
    repulsive: FloatArray
    target: tuple[float, float] = (math.nan, math.nan)  # the point the leader heads for


def licm_commands(inputs: ControlInputs, state: SrmState, params: LawParams) -> ControlOutputs:
    """LICM commands for a batch of agents: eq. (15) for the leader, eq. (16) for followers.

    ``paper`` law, literally:
        leader:   ``u_N = sat(gamma (q_t - q_N) + kappa c_N + mu f_N + Gamma)``
        follower: ``u_i = sat(epsilon c_i + mu f_i + Gamma)``
    ``licm`` law (default):
        leader:   ``u_N = sat(sat_{leader_speed}(gamma (g - q_N)) + kappa c_N + mu f_N + Gamma)``
        follower: ``u_i = sat(epsilon c_i + alpha mean_j v_j + mu f_i + Gamma)``
    with ``f`` the repulsion from obstacles (range ``rho_m``) and other agents (range ``rho_a``),
    ``sat`` the saturation to ``v_max``, ``v_j`` a neighbour's velocity estimated from its
    received broadcasts, ``alpha`` the feed-forward gain (below 1: the copying of neighbours'
    velocities must not sustain oscillations of its own) and ``g`` the target moved clear of the leader's sensed obstacles
    (:func:`clear_goal`).  The batch must hold at most one leader.
    """
    q = inputs.q
    n = len(q)
    if n == 1:
        return _one_agent_commands(inputs, state, params)
    c = consensus(n, inputs.nbr_owner, q[inputs.nbr_owner], inputs.nbr_q, inputs.nbr_offset_diff)
    f = repulsion(n, inputs.obs_owner, q[inputs.obs_owner], inputs.obs_q, params.rho_m, params.k_r) + repulsion(
        n, inputs.agent_owner, q[inputs.agent_owner], inputs.agent_q, params.rho_a, params.k_r
    )
    leader = inputs.is_leader[:, None]
    tx, ty = (float(v) for v in inputs.target)
    epsilon, kappa = (g[:, None] for g in consensus_gains(inputs, params))
    if params.law == "paper":
        goal = np.where(leader, attraction(q, inputs.target, params.gamma) + kappa * c, epsilon * c)
    else:
        lead = np.flatnonzero(inputs.is_leader)
        if len(lead):
            tx, ty = clear_goal((tx, ty), inputs.obs_q[inputs.obs_owner == lead[0]].tolist(), params.rho_m)
        pull = saturate(attraction(q, np.array([tx, ty]), params.gamma), params.leader_speed)
        count = np.bincount(inputs.vel_owner, minlength=n).astype(float)
        mean_v = (scatter_sum(n, inputs.vel_owner, inputs.vel) / np.where(count > 0, count, 1.0)[:, None]) * params.feedforward_gain
        goal = np.where(leader, pull + kappa * c, epsilon * c + mean_v)
    repulsive = params.mu * f
    gentle = ~inputs.is_leader if params.law != "paper" else None
    gamma, srm, triggered = stress_response(q, goal, repulsive, state, params, gentle)
    if params.law == "paper":
        u = saturate(goal + repulsive + gamma, params.v_max)
    else:  # licm: the leader's Gamma joins its bounded goal term, so that its detour does not outrun the formation
        # (a second saturation of an already bounded pull could move its last bit: only with Gamma on)
        detour = np.where((srm.hold > 0)[:, None], saturate(pull + gamma, params.leader_speed), pull)
        lead_u = detour + kappa * c + repulsive
        u = saturate(np.where(leader, lead_u, goal + repulsive + gamma), params.v_max)
    return ControlOutputs(u, srm, triggered, srm.hold > 0, goal, repulsive, (tx, ty))


def _row_sums(rows_x: list[float], rows_y: list[float]) -> tuple[float, float]:
    """Sequential sums from 0.0, exactly as :func:`scatter_sum` adds one agent's rows."""
    sx = sy = 0.0
    for x, y in zip(rows_x, rows_y):
        sx += x
        sy += y
    return sx, sy


def _repulsion_one(qx: float, qy: float, sources: list, action_range: float, k_r: float) -> tuple[float, float]:
    """:func:`repulsion` for one agent, operation for operation (inactive rows add +-0.0 too).
    The rows are added as they are made, in order from 0.0: :func:`_row_sums`'s additions, without
    the two lists."""
    fx = fy = 0.0
    for sx, sy in sources:
        ax, ay = qx - sx, qy - sy
        rho = math.sqrt(ax * ax + ay * ay)
        if rho <= action_range and rho > 0.0:
            factor = (k_r * (1.0 / rho - 1.0 / action_range) / (rho * rho)) / rho
        else:
            factor = 0.0 / 1.0
        fx += ax * factor
        fy += ay * factor
    return fx, fy


class SrmOne(NamedTuple):
    """:class:`SrmState` of one agent in plain Python numbers (the agent process's own state).
    Named tuples, not frozen dataclasses, for this and :class:`OneCommand`: the agent makes one of
    each per tick, and a frozen dataclass's ``__init__`` costs five times as much (2.2 against 0.4 us)."""

    stuck: int = 0
    hold: int = 0
    direction: tuple[float, float] = (0.0, 0.0)
    anchor: tuple[float, float] = (0.0, 0.0)
    age: int = -1  # -1: anchor not set yet
    repelled: bool = False
    since: int = NEVER

    @classmethod
    def of(cls, state: SrmState, i: int = 0) -> SrmOne:
        dx, dy = state.direction[i].tolist()
        ax, ay = state.anchor[i].tolist()
        return cls(int(state.stuck[i]), int(state.hold[i]), (dx, dy), (ax, ay), int(state.age[i]), bool(state.repelled[i]),
                   int(state.since[i]))

    def batch(self) -> SrmState:
        """As a batch of one."""
        return SrmState(np.array([self.stuck], dtype=np.int64), np.array([self.hold], dtype=np.int64), np.array([self.direction]),
                        np.array([self.anchor]), np.array([self.age], dtype=np.int64), np.array([self.repelled]),
                        np.array([self.since], dtype=np.int64))


class OneCommand(NamedTuple):
    """The outputs of :func:`licm_commands` for one agent, in plain Python numbers."""

    u: tuple[float, float]
    srm: SrmOne
    triggered: bool
    srm_active: bool
    goal: tuple[float, float]
    repulsive: tuple[float, float]
    target: tuple[float, float] = (math.nan, math.nan)


def one_agent_command(
    q: tuple[float, float],
    is_leader: bool,
    target: tuple[float, float],
    nbr: list,
    obstacles: list,
    agents: list,
    state: SrmOne,
    p: LawParams,
    velocities: list | None = None,
    degree: int = 0,
) -> OneCommand:
    """:func:`licm_commands` for one agent, in plain floats: what an agent process computes.

    ``nbr`` holds ``(x_j, y_j, dx_j - dx_i, dy_j - dy_i)`` per consensus neighbour, ``obstacles``
    and ``agents`` hold ``(x, y)`` rows, ``velocities`` the ``(vx, vy)`` estimates of the
    neighbours that have one (``licm`` law), each in the batch path's row order, ``degree`` the
    agent's number of formation neighbours (its gain's bound; 0: none).  At one agent numpy's
    per-call overhead is ten times the arithmetic.  Every operation below is the batch path's, in
    the same order, on IEEE doubles (+, -, *, / and sqrt are correctly rounded in both), so the
    results are bit-identical to the batch path's row - a unit test checks this on random inputs.
    """
    qx, qy = q
    # consensus, eq. (12)
    cx = cy = 0.0  # summed in row order from 0.0, as _row_sums adds
    for ox, oy, dx, dy in nbr:
        cx += (ox - qx) - dx
        cy += (oy - qy) - dy
    # repulsion, eq. (7) and (14): obstacles, then other agents
    fox, foy = _repulsion_one(qx, qy, obstacles, p.rho_m, p.k_r)
    fax, fay = _repulsion_one(qx, qy, agents, p.rho_a, p.k_r)
    fx, fy = fox + fax, foy + fay
    tx, ty = target
    k = p.consensus_gain(is_leader, degree)
    if p.law == "paper":
        if is_leader:
            gx, gy = p.gamma * (tx - qx) + k * cx, p.gamma * (ty - qy) + k * cy
        else:
            gx, gy = k * cx, k * cy
    elif is_leader:
        tx, ty = clear_goal((tx, ty), obstacles, p.rho_m)
        px, py = saturate_one(p.gamma * (tx - qx), p.gamma * (ty - qy), p.leader_speed)
        gx, gy = px + k * cx, py + k * cy
    else:
        vxs, vys = [], []
        for vx, vy in velocities or []:
            vxs.append(vx)
            vys.append(vy)
        mvx, mvy = _row_sums(vxs, vys)
        count = float(len(vxs)) if vxs else 1.0
        gx, gy = k * cx + (mvx / count) * p.feedforward_gain, k * cy + (mvy / count) * p.feedforward_gain
    rx, ry = p.mu * fx, p.mu * fy
    # stress response, eq. (9)
    triggered = False
    if p.srm_enabled:
        stuck, hold, age, repelled = state.stuck, state.hold, state.age, state.repelled
        (dirx, diry), (anx, any_) = state.direction, state.anchor
        goal_norm = _norm(gx, gy)
        lmp = _norm(rx, ry) > 0.0 and goal_norm > p.srm_min_goal_force and _norm(gx + rx, gy + ry) < p.srm_force_ratio * goal_norm
        stuck = stuck + 1 if lmp else 0
        if age < 0:
            anx, any_, age, repelled = qx, qy, 0, False
        else:
            age += 1
        repelled = repelled or _norm(rx, ry) > 0.0
        window_end = age >= p.srm_stall_window
        stalled = window_end and repelled and goal_norm > p.srm_stall_goal_force and _norm(qx - anx, qy - any_) < p.srm_stall_distance
        if window_end:
            anx, any_, age, repelled = qx, qy, 0, False
        hold = max(hold - 1, 0)
        triggered = (stuck >= p.srm_window or stalled) and hold == 0
        since = min(state.since + 1, NEVER)
        if triggered:
            denom = goal_norm if goal_norm > 0 else 1.0
            dirx, diry = -gy / denom, gx / denom
            if p.law != "paper" and not is_leader and state.since >= repeat_ticks(p):  # a follower's first kick: gentle
                share = gentle_share(p)
                dirx, diry = dirx * share, diry * share
            hold, stuck, since = p.srm_hold, 0, 0
        gamx, gamy = (p.srm_magnitude * dirx, p.srm_magnitude * diry) if hold > 0 else (0.0, 0.0)
        state = SrmOne(stuck, hold, (dirx, diry), (anx, any_), age, repelled, since)
    else:
        gamx = gamy = 0.0
    if is_leader and p.law != "paper":  # the batch path's order: (sat(pull + Gamma) + k c) + repulsion
        bx, by = saturate_one(px + gamx, py + gamy, p.leader_speed) if state.hold > 0 else (px, py)
        u = saturate_one((bx + k * cx) + rx, (by + k * cy) + ry, p.v_max)
    else:
        u = saturate_one((gx + rx) + gamx, (gy + ry) + gamy, p.v_max)
    return OneCommand(u, state, triggered, state.hold > 0, (gx, gy), (rx, ry), (tx, ty))


def _one_agent_commands(inputs: ControlInputs, state: SrmState, p: LawParams) -> ControlOutputs:
    """:func:`licm_commands` for a batch of one, through :func:`one_agent_command`."""
    nbr = [(ox, oy, dx, dy) for (ox, oy), (dx, dy) in zip(inputs.nbr_q.tolist(), inputs.nbr_offset_diff.tolist())]
    tx, ty = inputs.target.tolist()
    q = inputs.q[0].tolist()
    one = one_agent_command((q[0], q[1]), bool(inputs.is_leader[0]), (tx, ty), nbr, inputs.obs_q.tolist(), inputs.agent_q.tolist(),
                            SrmOne.of(state), p, inputs.vel.tolist(), 0 if inputs.degree is None else int(inputs.degree[0]))
    new_state = one.srm.batch() if p.srm_enabled else state
    return ControlOutputs(np.array([one.u]), new_state, np.array([one.triggered]), np.array([one.srm_active]),
                          np.array([one.goal]), np.array([one.repulsive]), one.target)
