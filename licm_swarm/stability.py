"""The formation graph and the gains, checked before a run (pure: a scenario in, figures and lines out).

With ``dt`` the tick, the consensus part of the law is the discrete step ``x+ = (I - dt K L) x`` (eq.
12 and 16, in the errors ``x_i = q_i - d_i`` relative to the leader), ``L = D - A`` the Laplacian of
the formation graph and ``K`` the diagonal of the agents' consensus gains.  It converges only while
every eigenvalue of ``dt K L`` lies inside the circle of radius 1 around 1; by Gershgorin's theorem
each eigenvalue lies in a disc centred on ``1 - dt k_i d_i`` with radius ``dt k_i d_i``, so
``dt k_i d_i < 1`` for every agent is enough (``< 1/2`` keeps every mode from overshooting).  The
``licm`` law caps each agent's gain at ``step_bound / (d_i dt)`` (``gains.step_bound``, default 0.8),
which meets that bound on any graph; docs/graphs.md derives it and measures it.

The whole linear loop - consensus, the leader's pull near its goal and the ``licm`` law's
velocity feed-forward (each follower adds ``alpha`` times its neighbours' mean velocity, estimated
over ``w`` ticks: a delay line) - is checked exactly for small formations: :func:`spectral_radius`
builds its state matrix and returns its largest eigenvalue's modulus.  Saturation and the APF only
shrink the margin, so a radius at or above 1 means the run will ring or cycle near the target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from licm_swarm.config import Scenario
from licm_swarm.formation import Formation

# formations up to this many agents get the exact spectral radius ((w + 1) N states); larger ones the Gershgorin bound
EXACT_MAX_AGENTS = 150


@dataclass(frozen=True)
class GraphReport:
    """What the formation graph and the gains make of the consensus step."""

    degree: list[int]  # formation neighbours of each agent (a_ij = 1: i listens to j)
    directed: bool  # some a_ij != a_ji
    isolated: list[int]  # 1-based ids with no formation neighbour
    unreached: list[int]  # 1-based ids no chain of neighbours links to the leader
    gains: list[float]  # each agent's consensus gain in effect (kappa for the leader)
    step_max: float  # max over agents of dt k_i d_i (Gershgorin: < 1 is stable)
    step_agent: int  # 1-based id where it is largest
    spectral_radius: float | None  # of the linearised closed loop (None: too large to work out here)

    @property
    def stable(self) -> bool:
        if self.spectral_radius is not None:
            return self.spectral_radius < 1.0
        return self.step_max < 1.0

    def as_dict(self) -> dict[str, object]:
        return {
            "directed": self.directed,
            "degree_max": max(self.degree) if self.degree else 0,
            "isolated": self.isolated,
            "unreached": self.unreached,
            "consensus_gain_min": min(self.gains) if self.gains else None,
            "consensus_gain_max": max(self.gains) if self.gains else None,
            "step_max": round(self.step_max, 6),
            "step_agent": self.step_agent,
            "spectral_radius": None if self.spectral_radius is None else round(self.spectral_radius, 6),
            "stable": self.stable,
        }


def adjacency(scenario: Scenario) -> np.ndarray:
    """(N, N) 0/1: ``a_ij = 1`` when agent i's consensus term uses agent j - the formation's own
    directed edges (:class:`Formation`: the adjacency as given, or both directions of every edge)."""
    form = Formation.from_scenario(scenario)
    out = np.zeros((form.n, form.n))
    out[form.edge_i, form.edge_j] = 1.0
    return out


def _gains(scenario: Scenario, degree: np.ndarray, leader: int) -> np.ndarray:
    from licm_swarm.agent.control import LawParams

    params = LawParams.from_scenario(scenario)
    return np.array([params.consensus_gain(i == leader, int(d)) for i, d in enumerate(degree)])


def closed_loop(scenario: Scenario, a: np.ndarray | None = None) -> np.ndarray:
    """The state matrix of the linearised law under the ideal channel, state ``(x(k), u(k-1), ...,
    u(k-w))``: ``u(k) = -M x(k) + alpha W mean(u(k-1..k-w))`` and ``x(k+1) = x(k) + dt u(k)``, with
    ``M = K L + gamma e_N e_N^T`` (the leader's pull inside its bound) and ``W`` the followers'
    averaging over their neighbours (zero without the feed-forward)."""
    a = adjacency(scenario) if a is None else a
    n = len(a)
    leader = scenario.agents.leader_id - 1
    degree = a.sum(axis=1)
    k = _gains(scenario, degree, leader)
    lap = np.diag(degree) - a
    m = k[:, None] * lap
    m[leader, leader] += scenario.gains.gamma
    c = scenario.control
    w = c.velocity_window if c.law == "licm" and c.feedforward_gain > 0 else 0
    dt = scenario.limits.dt
    if w == 0:
        return np.eye(n) - dt * m
    avg = a / np.where(degree > 0, degree, 1.0)[:, None]
    avg[leader] = 0.0
    u_past = c.feedforward_gain * avg / w  # weight of each of u(k-1) .. u(k-w)
    size = (w + 1) * n
    t = np.zeros((size, size))
    t[:n, :n] = np.eye(n) - dt * m
    t[n : 2 * n, :n] = -m
    for lag in range(w):
        cols = slice((lag + 1) * n, (lag + 2) * n)
        t[:n, cols] = dt * u_past
        t[n : 2 * n, cols] = u_past
    for lag in range(1, w):  # the delay line: u(k-lag) moves to u(k-lag-1)
        t[(lag + 1) * n : (lag + 2) * n, lag * n : (lag + 1) * n] = np.eye(n)
    return t


def spectral_radius(scenario: Scenario) -> float:
    """The modulus of the linearised closed loop's largest eigenvalue (< 1: every mode decays)."""
    return float(np.max(np.abs(np.linalg.eigvals(closed_loop(scenario)))))


def _reached(a: np.ndarray, leader: int) -> set[int]:
    """Agents linked to the leader by a chain of neighbours: j reaches i when i listens to j (a_ij = 1)."""
    seen, todo = {leader}, [leader]
    while todo:
        j = todo.pop()
        for i in np.flatnonzero(a[:, j]).tolist():
            if i not in seen:
                seen.add(i)
                todo.append(i)
    return seen


def report(scenario: Scenario) -> GraphReport:
    a = adjacency(scenario)
    n = len(a)
    leader = scenario.agents.leader_id - 1
    degree = a.sum(axis=1).astype(int)
    gains = _gains(scenario, degree, leader)
    step = scenario.limits.dt * gains * degree
    worst = int(np.argmax(step)) if n else 0
    reached = _reached(a, leader)
    return GraphReport(
        degree=degree.tolist(),
        directed=bool((a != a.T).any()),
        isolated=[i + 1 for i in range(n) if degree[i] == 0 and i != leader],
        unreached=[i + 1 for i in range(n) if i not in reached and degree[i] > 0],
        gains=gains.tolist(),
        step_max=float(step[worst]) if n else 0.0,
        step_agent=worst + 1,
        spectral_radius=spectral_radius(scenario) if n <= EXACT_MAX_AGENTS else None,
    )


def blocked_places(scenario: Scenario) -> list[tuple[int, int, float]]:
    """(agent, obstacle, distance), 1-based: the followers whose place at the target lies within rho_m of an
    obstacle - its repulsion holds them off their place, so the formation may never settle within tolerance."""
    form = Formation.from_scenario(scenario)
    if not len(form.obstacles):
        return []
    places = form.target + form.offsets - form.offsets[form.leader]
    d = np.linalg.norm(places[:, None, :] - form.obstacles[None, :, :], axis=2)
    out = []
    for i in range(form.n):
        j = int(np.argmin(d[i]))
        if i != form.leader and d[i, j] < scenario.gains.rho_m:
            out.append((i + 1, j + 1, float(d[i, j])))
    return out


def _ids(ids: list[int]) -> str:
    return ", ".join(str(i) for i in ids[:10]) + (f" and {len(ids) - 10} more" if len(ids) > 10 else "")


def warnings(scenario: Scenario, rep: GraphReport | None = None) -> list[str]:
    """One line per way the formation graph or the gains keep the formation from forming or settling."""
    rep = report(scenario) if rep is None else rep
    graph = "agents.edges" if scenario.agents.edges is not None else "agents.adjacency"  # the key the user wrote
    out = []
    if rep.isolated:
        out.append(f"warning: {graph}: agent{'s' if len(rep.isolated) > 1 else ''} {_ids(rep.isolated)} "
                   "have no formation neighbours: nothing pulls them to their places")
    if rep.unreached:
        out.append(f"warning: {graph}: agent{'s' if len(rep.unreached) > 1 else ''} {_ids(rep.unreached)} "
                   "are linked to the leader by no chain of neighbours (the graph is not connected): they cannot follow it")
    blocked = blocked_places(scenario)
    if blocked:
        agent, obstacle, dist = min(blocked, key=lambda b: b[2])
        others = f" (and {len(blocked) - 1} more)" if len(blocked) > 1 else ""
        out.append(f"warning: agents.offsets: agent {agent}'s place at the target lies {dist:.2f} from obstacle {obstacle}, "
                   f"within rho_m = {scenario.gains.rho_m:g}{others}: its repulsion holds the agent off its place and the "
                   "formation may never settle (stop.formation_tolerance)")
    if not rep.stable:
        i = rep.step_agent
        k, d = rep.gains[i - 1], rep.degree[i - 1]
        name = "gains.kappa" if i == scenario.agents.leader_id else "gains.epsilon"
        radius = f"spectral radius {rep.spectral_radius:.3f}" if rep.spectral_radius is not None else "Gershgorin bound"
        out.append(f"warning: {name}: gain {k:g} x degree {d} x dt {scenario.limits.dt:g} = {rep.step_max:.3g} at agent {i}: "
                   f"the consensus step leaves the unit circle ({radius} >= 1) and the formation will cycle near the "
                   "target; leave epsilon and kappa unset (capped by degree) or set gains.step_bound")
    return out
