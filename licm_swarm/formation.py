"""The static, array form of a scenario's formation and environment, shared by every process.

Kept free of scipy so that agent processes start fast (see ``licm-swarm bench``: start-up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from licm_swarm.config import Scenario

# the stream of the start jitter's draws, apart from the channel's (the same seed must not couple them)
START_STREAM = 0x5354


def _initial(scenario: Scenario) -> np.ndarray:
    """(N, 2) initial positions: as given, or displaced by the seeded start jitter (``agents.start_jitter``)."""
    q = np.array([p[:2] for p in scenario.agents.initial], dtype=float)
    jitter = scenario.agents.start_jitter
    if jitter > 0:
        q = q + np.random.default_rng([scenario.seed, START_STREAM]).uniform(-jitter, jitter, size=q.shape)
    return q


@dataclass(frozen=True)
class Formation:
    """Static, array form of a scenario's formation and environment (0-based indices)."""

    n: int
    leader: int
    offsets: np.ndarray  # (N, 2) desired offsets d_i from the leader
    edge_i: np.ndarray  # (E,) directed edges, both directions, sorted by (i, j)
    edge_j: np.ndarray
    neighbours: tuple[tuple[int, ...], ...]  # per agent, sorted ids j with a_ij = 1
    target: np.ndarray  # (2,)
    obstacles: np.ndarray  # (M, 2)
    initial: np.ndarray  # (N, 2)
    initial_heading: np.ndarray  # (N,)

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> Formation:
        a = scenario.agents
        if a.adjacency is not None:  # as the paper's consensus term reads it: i listens to j where a_ij = 1
            directed = [(i, j) for i, row in enumerate(a.adjacency) for j, v in enumerate(row) if v]
        else:
            pairs = a.edge_list()
            directed = sorted(set(pairs) | {(j, i) for i, j in pairs})
        edge_i = np.array([p[0] for p in directed], dtype=np.int64)
        edge_j = np.array([p[1] for p in directed], dtype=np.int64)
        neighbours: list[list[int]] = [[] for _ in range(a.n)]
        for i, j in directed:
            neighbours[i].append(j)
        return cls(
            n=a.n,
            leader=a.leader_id - 1,
            offsets=np.array(a.offsets, dtype=float).T.copy(),
            edge_i=edge_i,
            edge_j=edge_j,
            neighbours=tuple(tuple(nb) for nb in neighbours),
            target=np.array(scenario.environment.target, dtype=float),
            obstacles=np.array(scenario.environment.obstacles, dtype=float).reshape(-1, 2),
            initial=_initial(scenario),
            initial_heading=np.array([p[2] for p in a.initial], dtype=float),
        )

    @property
    def degree(self) -> np.ndarray:
        """(N,) number of formation neighbours of each agent."""
        return np.array([len(nb) for nb in self.neighbours], dtype=np.int64)

    def neighbours_in_effect(self, i: int, dead: set[int] | frozenset[int], repair: bool) -> tuple[int, ...]:
        """Agent i's consensus neighbours once the agents ``dead`` (0-based) are gone: its formation
        neighbours; with ``repair``, when every one of them is dead, every live agent instead (with the
        offsets the formation gives them): an agent whose neighbours all crashed is not stranded.  Its
        formation neighbours take over again as soon as one of them is back."""
        own = self.neighbours[i]
        if not repair or not own or any(j not in dead for j in own):
            return own
        return tuple(j for j in range(self.n) if j != i and j not in dead)

