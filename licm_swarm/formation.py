"""The static, array form of a scenario's formation and environment, shared by every process.

Kept free of scipy so that agent processes start fast (see ``licm-swarm bench``: start-up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from licm_swarm.config import Scenario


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
            initial=np.array([p[:2] for p in a.initial], dtype=float),
            initial_heading=np.array([p[2] for p in a.initial], dtype=float),
        )

    @property
    def degree(self) -> np.ndarray:
        """(N,) number of formation neighbours of each agent."""
        return np.array([len(nb) for nb in self.neighbours], dtype=np.int64)
