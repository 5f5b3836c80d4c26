"""Built-in scenarios: the paper's three experiments and formation generators for any N.

The paper's scenarios live in ``configs/*.toml`` (shipped inside the package as
``licm_swarm.configs``) so that the files a user reads are the single source of truth.  The
generators build the same kind of raw mapping, in the paper's environment, for any number of
agents; :func:`resolve` turns a ``--shape``/``--config``/``--set`` triple into a validated
:class:`~licm_swarm.config.Scenario`.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm.config import ConfigError, Scenario, apply_overrides, read_json, read_toml, validate

PAPER_SHAPES = ("triangle", "square", "hexagon")
GENERATED_SHAPES = ("polygon", "line", "wedge", "grid")
SHAPES = PAPER_SHAPES + GENERATED_SHAPES

PAPER_OBSTACLES = [[0.0, 1.5], [4.0, 3.0], [3.0, 8.8], [7.0, 5.0], [15.0, 16.0]]
PAPER_TARGET = [14.0, 14.0]
DEFAULT_START = (-4.0, -2.0)
# The paper's runs start every agent at least this far from the target (23.01: the hexagon's agent
# 5); a generated formation starts no nearer, so that every run is a journey past the obstacles
PAPER_START_DISTANCE = 23.0
OBSTACLE_START_CLEARANCE = 1.2  # no agent starts within an obstacle's action range (rho_m = 1)


def paper_scenario_data(shape: str) -> dict[str, Any]:
    """Raw mapping of one of the paper's scenarios, read from the packaged TOML file."""
    ref = resources.files("licm_swarm.configs").joinpath(f"{shape}.toml")
    with resources.as_file(ref) as path:
        return read_toml(Path(path))


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def _polygon(n: int, spacing: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Regular n-gon with side ``spacing``; the leader (last index) at the front vertex (+x)."""
    radius = spacing / (2.0 * math.sin(math.pi / n))
    # agent n-1 -> vertex 0 at angle 0 (front); the C library's cos and sin (numpy's depend on the
    # CPU: the same scenario must make the same offsets on every machine)
    angles = [2.0 * math.pi * ((i + 1) % n) / n for i in range(n)]
    pts = radius * np.array([[math.cos(a), math.sin(a)] for a in angles])
    edges = [(i, (i + 1) % n) for i in range(n)] if n > 2 else [(0, 1)]
    return pts, edges


def _line(n: int, spacing: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Line abreast across the direction of travel, leader in the middle; chain topology."""
    slots = sorted(range(n), key=lambda i: (abs(i - (n - 1) / 2), i))
    # the leader (index n-1) takes the middle slot; the others fill left/right by distance
    order = [n - 1] + [i for i in range(n - 1)]
    ys = np.empty(n)
    for agent, slot in zip(order, slots):
        ys[agent] = (slot - (n - 1) / 2) * spacing
    pts = np.stack([np.zeros(n), ys], axis=1)
    along = sorted(range(n), key=lambda i: ys[i])
    edges = [(along[i], along[i + 1]) for i in range(n - 1)]
    return pts, edges


def _wedge(n: int, spacing: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """V formation with the leader at the apex; each arm a chain, paired arm slots cross-linked."""
    pts = np.zeros((n, 2))
    edges: list[tuple[int, int]] = []
    half = math.radians(35.0)
    prev = {+1: n - 1, -1: n - 1}
    rank = {+1: 0, -1: 0}
    last_of_rank: dict[int, int] = {}
    for i in range(n - 1):
        side = +1 if i % 2 == 0 else -1
        rank[side] += 1
        r = rank[side] * spacing
        pts[i] = (-r * math.cos(half), side * r * math.sin(half))
        edges.append((prev[side], i))
        prev[side] = i
        if rank[side] in last_of_rank:
            edges.append((last_of_rank[rank[side]], i))
        else:
            last_of_rank[rank[side]] = i
    return pts, edges


def _grid(n: int, spacing: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Near-square grid, leader in the middle of the front row; 4-neighbour topology."""
    cols = max(1, math.ceil(math.sqrt(n)))
    cells = [(r, c) for r in range(math.ceil(n / cols)) for c in range(cols)][:n]
    front_mid = cols // 2
    # leader takes cell (0, front_mid); the others take the rest in order
    cells.remove((0, front_mid))
    cells.append((0, front_mid))
    pts = np.array([(-r * spacing, (c - front_mid) * spacing) for r, c in cells], dtype=float)
    index = {cell: i for i, cell in enumerate(cells)}
    edges = []
    for (r, c), i in index.items():
        for nb in ((r + 1, c), (r, c + 1)):
            if nb in index:
                edges.append((i, index[nb]))
    return pts, edges


_GENERATORS = {"polygon": _polygon, "line": _line, "wedge": _wedge, "grid": _grid}


def generated_scenario_data(
    shape: str,
    n: int,
    spacing: float = 1.5,
    seed: int = 0,
    start: tuple[float, float] = DEFAULT_START,
    target: tuple[float, float] = (PAPER_TARGET[0], PAPER_TARGET[1]),
    obstacles: list[list[float]] | None = None,
    jitter: float = 0.4,
    min_distance: float = PAPER_START_DISTANCE,
) -> dict[str, Any]:
    """Raw mapping for a generated formation of ``n`` agents in the paper's environment.

    The formation faces the target (leader in front); agents start at their slots around
    ``start`` displaced by a seeded uniform jitter, backed off (away from the target) until every
    agent is at least ``min_distance`` from the target and none starts within
    ``OBSTACLE_START_CLEARANCE`` of an obstacle: a large formation centred on ``start`` would
    otherwise start with its leader next to the target.
    """
    if shape not in _GENERATORS:
        raise ConfigError(f"unknown shape {shape!r}; choose one of {', '.join(SHAPES)}")
    minimum = 3 if shape == "polygon" else 2
    if n < minimum:
        raise ConfigError(f"--agents: the {shape} shape needs at least {minimum} agents, got {n}")
    obstacles = PAPER_OBSTACLES if obstacles is None else obstacles
    local, edges = _GENERATORS[shape](n, spacing)
    heading = math.atan2(target[1] - start[1], target[0] - start[0])
    offsets = _rotate(local - local[n - 1], heading)
    offsets[n - 1] = 0.0
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-jitter, jitter, size=(n, 2))
    thetas = rng.uniform(-math.pi, math.pi, size=n)
    centre = offsets.mean(axis=0)
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    back = np.array([math.cos(heading), math.sin(heading)])
    goal = np.asarray(target, dtype=float)
    for step in range(10_000):
        origin = np.asarray(start) - step * 0.5 * back
        q0 = origin - centre + offsets + noise
        far = np.min(np.linalg.norm(q0 - goal, axis=1)) >= min_distance
        clear = len(obs) == 0 or np.min(np.linalg.norm(q0[:, None, :] - obs[None], axis=2)) > OBSTACLE_START_CLEARANCE
        if far and clear:
            break
    else:  # pragma: no cover - backing off always clears a finite set of obstacles
        raise ConfigError(f"--shape {shape}: found no start clear of the obstacles")
    return {
        "name": f"{shape}-{n}",
        "seed": seed,
        "agents": {
            "initial": [[float(x), float(y), float(t)] for (x, y), t in zip(q0, thetas)],
            "edges": [[a + 1, b + 1] for a, b in edges],
            "offsets": [[float(v) for v in offsets[:, 0]], [float(v) for v in offsets[:, 1]]],
        },
        "environment": {"obstacles": [list(map(float, o)) for o in obs], "target": list(map(float, target))},
    }


def resolve(
    shape: str | None = None,
    config: Path | None = None,
    agents: int | None = None,
    overrides: list[str] | None = None,
    spacing: float = 1.5,
) -> Scenario:
    """Build the scenario a command runs: a file, a paper shape or a generator, then overrides."""
    overrides = overrides or []
    if config is not None and shape is not None:
        raise ConfigError("give --shape or --config, not both")
    if config is not None:
        # a resolved scenario (a run directory's scenario.json) or a TOML file
        data = read_json(config) if config.suffix == ".json" else read_toml(config)
        source = str(config)
    else:
        shape = shape or "triangle"
        if shape in PAPER_SHAPES:
            if agents is not None:
                raise ConfigError(f"--agents: the paper's {shape} has a fixed number of agents")
            data = paper_scenario_data(shape)
        elif shape in GENERATED_SHAPES:
            # the scenario's seed (a --set seed=...) drives the generated start, as it drives every draw
            seed = apply_overrides({}, [o for o in overrides if o.replace(" ", "").startswith("seed=")]).get("seed", 0)
            seed = seed if isinstance(seed, int) and seed >= 0 else 0  # a bad seed is validate's to refuse
            data = generated_scenario_data(shape, agents if agents is not None else 8, spacing=spacing, seed=seed)
        else:
            raise ConfigError(f"unknown shape {shape!r}; choose one of {', '.join(SHAPES)}")
        source = f"--shape {shape}"
    return validate(apply_overrides(data, overrides), source)
