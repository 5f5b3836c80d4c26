"""The viewer's pure core: ticks of a run as arrays, and what a view draws of them (numpy in, numpy out).

Both the live view (``up --view``, ``sim --view``) and the replay (``view RUN_DIR``, ``export``)
turn their input into :class:`SwarmTicks` (B consecutive ticks) and hand them, with the run's
:class:`RunStatic`, to the functions below; the Rerun, MCAP and animation writers only do I/O
around what these return.  Nothing here reads a file, a clock or a socket.

Agent indices are 0-based; labels are the 1-based ids of the rest of the project.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from licm_swarm import geometry
from licm_swarm.config import Scenario
from licm_swarm.formation import Formation
from licm_swarm.supervisor.figures import step_reversals, tick_figures

# colours (RGBA): agent states, link states
LEADER = (214, 39, 40, 255)
FOLLOWER = (31, 119, 180, 255)
DEAD = (110, 110, 110, 255)
FROZEN = (23, 190, 207, 255)
SRM = (255, 127, 14, 255)
DESIRED = (150, 150, 150, 255)
GRAPH_EDGE = (90, 90, 90, 160)
OBSTACLE = (0, 0, 0, 255)
RHO_M = (127, 127, 127, 255)
TARGET = (255, 215, 0, 255)
LINK_DELIVERED = (44, 160, 44)
LINK_LATE = (255, 127, 14)
LINK_DROPPED = (214, 39, 40)
LINK_SILENT = (160, 160, 160)  # in range, nothing confirmed this tick (in flight, or lost on the way)
LINK_STATES = ("silent", "delivered", "late", "dropped")
_LINK_RGB = np.array([LINK_SILENT, LINK_DELIVERED, LINK_LATE, LINK_DROPPED], dtype=np.uint8)

TRAIL_TICKS = 40  # length of each agent's trail
AGE_FADE = 40  # alpha lost per tick of age of the last delivered broadcast
MIN_ALPHA = 50


@dataclass
class LinkTicks:
    """Per-tick link grids of B ticks, (B, N, N), sender row, receiver column (docs/protocol.md).

    ``sent``, ``dropped`` and ``late`` are None where the source does not have them (a run
    directory's ``links.npz`` keeps ``in_range``, ``delivered`` and ``age`` per tick)."""

    in_range: np.ndarray  # bool
    delivered: np.ndarray  # counts
    age: np.ndarray  # k - tick of the delivered broadcast, -1 where none
    sent: np.ndarray | None = None
    dropped: np.ndarray | None = None
    late: np.ndarray | None = None

    def state(self, r: int) -> np.ndarray:
        """(N, N) :func:`link_state` of row ``r``."""
        return link_state(self.delivered[r], None if self.late is None else self.late[r], None if self.dropped is None else self.dropped[r])

    def rows(self, sl: slice) -> LinkTicks:
        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[sl]

        return LinkTicks(self.in_range[sl], self.delivered[sl], self.age[sl], cut(self.sent), cut(self.dropped), cut(self.late))


@dataclass
class SwarmTicks:
    """B consecutive ticks of a run: row b is one tick."""

    tick: np.ndarray  # (B,) int64
    q: np.ndarray  # (B, N, 2)
    alive: np.ndarray  # (B, N) bool
    srm: np.ndarray  # (B, N) bool: SRM active
    leader: np.ndarray  # (B,) int64, 0-based
    frozen: np.ndarray  # (B, N) bool: SIGSTOPped by a fault
    late_cmds: np.ndarray  # (B,) commands that missed their tick's deadline
    links: LinkTicks | None = None

    def __len__(self) -> int:
        return len(self.tick)

    def rows(self, sl: slice) -> SwarmTicks:
        return SwarmTicks(self.tick[sl], self.q[sl], self.alive[sl], self.srm[sl], self.leader[sl], self.frozen[sl],
                          self.late_cmds[sl], None if self.links is None else self.links.rows(sl))


@dataclass(frozen=True)
class FaultWindow:
    """A fault as a span of ticks (``end`` None: to the end of the run)."""

    label: str
    start: int
    end: int | None


@dataclass
class RunStatic:
    """What does not change during a run."""

    name: str
    scenario: Scenario
    form: Formation
    edges: np.ndarray  # (E, 2) undirected graph edges i < j
    faults: list[FaultWindow] = field(default_factory=list)

    @classmethod
    def of(cls, scenario: Scenario, faults: list[FaultWindow] | None = None) -> RunStatic:
        form = Formation.from_scenario(scenario)
        pairs = sorted({(int(min(i, j)), int(max(i, j))) for i, j in zip(form.edge_i, form.edge_j) if i != j})
        return cls(scenario.name, scenario, form, np.array(pairs, dtype=np.int64).reshape(-1, 2), list(faults or []))

    @property
    def n(self) -> int:
        return self.form.n

    @property
    def rho_m(self) -> float:
        return float(self.scenario.gains.rho_m)


def scheduled_faults(scenario: Scenario) -> list[FaultWindow]:
    """The scenario's fault schedule as spans (what ``up`` will inject; ``sim`` refuses faults)."""
    from licm_swarm.supervisor.faults import describe

    out = []
    for i, f in enumerate(scenario.faults):
        end = f.end
        if f.kind == "crash":
            end = f.start + f.restart_after if f.restart_after else None
        out.append(FaultWindow(f"{i} {describe(f)}", int(f.start), None if end is None else int(end)))
    return out


def ideal_links(q: np.ndarray, alive: np.ndarray, rho_com: float) -> LinkTicks:
    """The engine's ideal channel as link grids: every live pair within ``rho_com`` delivers, age 0."""
    b, n = alive.shape
    d = geometry.norm2(q[:, :, None, :] - q[:, None, :, :])
    both = alive[:, :, None] & alive[:, None, :] & ~np.eye(n, dtype=bool)[None]
    in_range = both & (d <= rho_com)
    counts = in_range.astype(np.uint8)
    return LinkTicks(in_range, counts, np.where(in_range, 0, -1).astype(np.int32), counts, np.zeros_like(counts), np.zeros_like(counts))


# -- the swarm ---------------------------------------------------------------------------------------
def agent_colors(alive: np.ndarray, frozen: np.ndarray, leader: int) -> np.ndarray:
    """(N, 4) uint8: dead grey, frozen cyan, the leader red, followers blue."""
    n = len(alive)
    out = np.tile(np.array(FOLLOWER, dtype=np.uint8), (n, 1))
    out[leader] = LEADER
    out[frozen] = FROZEN
    out[~alive] = DEAD
    return out


def agent_radii(n: int, leader: int, agent_radius: float) -> np.ndarray:
    r = np.full(n, max(agent_radius, 0.08), dtype=np.float32)
    r[leader] *= 1.6
    return r


def desired_positions(q: np.ndarray, leader: int, offsets: np.ndarray) -> np.ndarray:
    """(N, 2) where the formation wants each agent, given the leader's position: q_L + d_i - d_L."""
    return q[leader][None, :] + offsets - offsets[leader][None, :]


def graph_strips(q: np.ndarray, alive: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E', 2, 2) segments of the formation graph's edges between live agents."""
    keep = alive[edges[:, 0]] & alive[edges[:, 1]] if len(edges) else np.zeros(0, dtype=bool)
    e = edges[keep]
    return np.stack([q[e[:, 0]], q[e[:, 1]]], axis=1) if len(e) else np.zeros((0, 2, 2))


def link_state(delivered: np.ndarray, late: np.ndarray | None, dropped: np.ndarray | None) -> np.ndarray:
    """(N, N) index into :data:`LINK_STATES` of every directed link this tick: dropped over late over delivered."""
    state = np.where(delivered > 0, 1, 0)
    if late is not None:
        state = np.where(late > 0, 2, state)
    if dropped is not None:
        state = np.where(dropped > 0, 3, state)
    return state.astype(np.int8)


def link_halves(q: np.ndarray, in_range: np.ndarray, state: np.ndarray, age: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tick's directed links i -> j in range as half segments from q_i to the midpoint (so both
    directions of a pair show): segments (L, 2, 2), colours (L, 4) uint8 faded by age, and the
    (L, 2) sender/receiver pairs."""
    i, j = np.nonzero(in_range)
    seg = np.stack([q[i], 0.5 * (q[i] + q[j])], axis=1)
    rgb = _LINK_RGB[state[i, j]]
    a = age[i, j].astype(np.int64)
    alpha = np.where(a < 0, MIN_ALPHA, np.clip(255 - AGE_FADE * a, MIN_ALPHA, 255)).astype(np.uint8)
    return seg, np.concatenate([rgb, alpha[:, None]], axis=1), np.stack([i, j], axis=1)


def trails(q_history: np.ndarray) -> np.ndarray:
    """(N, T, 2) each agent's path over the ``T`` rows of ``q_history`` (T, N, 2)."""
    return np.transpose(q_history, (1, 0, 2))


# -- the timelines -----------------------------------------------------------------------------------
def lambda2(connected: np.ndarray, alive: np.ndarray) -> float:
    """Algebraic connectivity of the live agents' graph where i ~ j when a message went either way
    (``connected`` (N, N) bool): the second-smallest Laplacian eigenvalue, 0 when disconnected."""
    live = np.flatnonzero(alive)
    if len(live) < 2:
        return 0.0
    w = connected[np.ix_(live, live)]
    w = (w | w.T).astype(float)
    np.fill_diagonal(w, 0.0)
    lap = np.diag(w.sum(axis=1)) - w
    values = np.linalg.eigvalsh(lap)
    return max(float(values[1]), 0.0)


def lambda2_batch(connected: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(B,) :func:`lambda2` of B ticks with one batched eigenvalue call: a dead agent's row is a
    decoupled diagonal entry far above every live eigenvalue, so it never is among the two smallest."""
    b, n = alive.shape
    if n < 2:
        return np.zeros(b)
    both = alive[:, :, None] & alive[:, None, :]
    w = ((connected | connected.transpose(0, 2, 1)) & both).astype(float)
    w[:, np.arange(n), np.arange(n)] = 0.0
    lap = -w
    far = 1e6 * (n + 1)
    lap[:, np.arange(n), np.arange(n)] = w.sum(axis=2) + np.where(alive, 0.0, far)
    values = np.linalg.eigvalsh(lap)
    out = np.maximum(values[:, 1], 0.0)
    return np.where(alive.sum(axis=1) >= 2, out, 0.0)


def clearances(q: np.ndarray, alive: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B,) nearest live agent to an obstacle, and nearest pair of live agents (NaN where none)."""
    b, n = alive.shape
    if len(obstacles):
        d = geometry.norm2(q[:, :, None, :] - obstacles[None, None, :, :]).min(axis=2)
        obs = np.where(alive, d, np.inf).min(axis=1)
    else:
        obs = np.full(b, np.inf)
    if n > 1:
        i, j = np.triu_indices(n, 1)
        d = geometry.norm2(q[:, i] - q[:, j])
        sep = np.where(alive[:, i] & alive[:, j], d, np.inf).min(axis=1)
    else:
        sep = np.full(b, np.inf)
    return np.where(np.isfinite(obs), obs, np.nan), np.where(np.isfinite(sep), sep, np.nan)


@dataclass
class Timelines:
    """The per-tick series of B ticks (scalars; NaN where a figure does not exist)."""

    formation_error: np.ndarray
    leader_distance: np.ndarray
    goal: np.ndarray  # (B, 2)
    obstacle_clearance: np.ndarray
    agent_separation: np.ndarray
    lambda2: np.ndarray
    late_cmds: np.ndarray  # cumulative
    injected: np.ndarray | None  # cumulative dropped broadcasts (None without the grids)
    unaccounted: np.ndarray | None  # cumulative sent - dropped - delivered - late: incidental loss + in flight
    link_injected: np.ndarray | None  # (B, E2) cumulative, per directed graph edge
    link_unaccounted: np.ndarray | None
    reversals: np.ndarray | None = None  # (B,) agents whose step reversed, seen at that tick (supervisor.figures)


class TimelineState:
    """Running sums across batches (the cumulative series go on from one batch to the next)."""

    def __init__(self, n: int) -> None:
        self.late = 0
        self.sent = np.zeros((n, n), dtype=np.int64)
        self.dropped = np.zeros((n, n), dtype=np.int64)
        self.delivered = np.zeros((n, n), dtype=np.int64)
        self.late_links = np.zeros((n, n), dtype=np.int64)
        self.last_q = np.zeros((0, n, 2))  # the batch before's last two ticks: the steps that a reversal compares
        self.last_alive = np.zeros((0, n), dtype=bool)


def directed_edges(edges: np.ndarray) -> np.ndarray:
    """(2E, 2) both directions of every undirected edge."""
    return np.concatenate([edges, edges[:, ::-1]]) if len(edges) else edges


def timelines(static: RunStatic, ticks: SwarmTicks, state: TimelineState) -> Timelines:
    """The timelines of a batch; ``state`` carries the cumulative sums over from the previous batch."""
    fig = tick_figures(static.scenario, static.form, ticks.q, ticks.alive, ticks.leader)
    obs, sep = clearances(ticks.q, ticks.alive, static.form.obstacles)
    links = ticks.links
    lam = np.zeros(len(ticks))
    injected = unaccounted = link_inj = link_un = None
    if links is not None:
        lam = lambda2_batch(links.delivered > 0, ticks.alive)
        if links.sent is not None and links.dropped is not None:
            late = links.late if links.late is not None else np.zeros_like(links.sent)
            cum = [np.cumsum(a.astype(np.int64), axis=0) + base[None] for a, base in
                   ((links.sent, state.sent), (links.dropped, state.dropped), (links.delivered, state.delivered),
                    (late, state.late_links))]
            sent, dropped, delivered, late_c = cum
            un = np.maximum(sent - dropped - delivered - late_c, 0)
            injected, unaccounted = dropped.sum(axis=(1, 2)).astype(float), un.sum(axis=(1, 2)).astype(float)
            de = directed_edges(static.edges)
            link_inj = dropped[:, de[:, 0], de[:, 1]].astype(float)
            link_un = un[:, de[:, 0], de[:, 1]].astype(float)
            state.sent, state.dropped, state.delivered, state.late_links = sent[-1], dropped[-1], delivered[-1], late_c[-1]
    else:
        lam[:] = np.nan
    q = np.concatenate([state.last_q, ticks.q])
    alive = np.concatenate([state.last_alive, ticks.alive])
    rev = step_reversals(q, alive, static.scenario.limits.v_max * static.scenario.limits.dt).sum(axis=1).astype(float)
    reversals = np.concatenate([np.full(len(ticks) - len(rev), np.nan), rev])  # a run's first two ticks have no step pair
    state.last_q, state.last_alive = q[-2:], alive[-2:]
    late_cum = state.late + np.cumsum(ticks.late_cmds.astype(np.int64))
    if len(late_cum):
        state.late = int(late_cum[-1])
    return Timelines(fig.formation_error, fig.leader_distance, fig.goal, obs, sep, lam, late_cum.astype(float),
                     injected, unaccounted, link_inj, link_un, reversals)


def fault_active(windows: list[FaultWindow], tick: np.ndarray) -> np.ndarray:
    """(B, F) bool: which fault windows hold at each tick."""
    out = np.zeros((len(tick), len(windows)), dtype=bool)
    for f, w in enumerate(windows):
        out[:, f] = (tick >= w.start) & ((tick < w.end) if w.end is not None else True)
    return out
