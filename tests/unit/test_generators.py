"""Generated formations are real tasks: they start as far from the target as the paper's, clear of the obstacles."""

from __future__ import annotations

import numpy as np
import pytest

from licm_swarm.scenarios import GENERATED_SHAPES, OBSTACLE_START_CLEARANCE, PAPER_SHAPES, PAPER_START_DISTANCE, resolve


def _start(shape: str, n: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sc = resolve(shape, agents=n)
    q0 = np.array([a[:2] for a in sc.agents.initial])
    return q0, np.asarray(sc.environment.target, dtype=float), np.asarray(sc.environment.obstacles, dtype=float).reshape(-1, 2)


def test_the_paper_starts_no_nearer_than_the_generators_require() -> None:
    nearest = min(float(np.min(np.linalg.norm(q0 - t, axis=1))) for q0, t, _ in (_start(s) for s in PAPER_SHAPES))
    assert PAPER_START_DISTANCE <= nearest < PAPER_START_DISTANCE + 0.5


@pytest.mark.parametrize("shape", GENERATED_SHAPES)
@pytest.mark.parametrize("n", [3, 8, 24, 100, 250])
def test_a_generated_formation_starts_far_from_the_target_and_clear_of_the_obstacles(shape: str, n: int) -> None:
    q0, target, obstacles = _start(shape, n)
    assert len(q0) == n
    assert np.min(np.linalg.norm(q0 - target, axis=1)) >= PAPER_START_DISTANCE
    assert np.min(np.linalg.norm(q0[:, None, :] - obstacles[None], axis=2)) > OBSTACLE_START_CLEARANCE
