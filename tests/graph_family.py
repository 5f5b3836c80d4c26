"""A family of formations beyond the paper's three rings: the law must hold on all of them.

The family: the paper's three scenarios; every generator (polygon, line, wedge, grid) at N = 3, 4,
6, 9, 12, 16, 24 in the paper's field; and, over the positions of a 6- and a 12-agent polygon, the
graph kinds ring, ring + leader-to-all, complete, star (leader at the centre), wheel, k-nearest
(k = 3) and a connected random geometric graph, each in the paper's field, an empty field and a
seeded field of scattered obstacles.  Each runs in the in-process engine with
``k_max = max(800, 4 d0 / leader_speed)`` (``d0`` the longest journey of an agent, from its start to
its place at the target: four times the ticks it needs at the leader's bounded speed, for the
waiting, the detours and the settling).

``python -m tests.graph_family --write`` regenerates the table of docs/graphs.md (both laws).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm import engine
from licm_swarm.config import Scenario, validate
from licm_swarm.formation import Formation
from licm_swarm.geometry import formation_errors_batch
from licm_swarm.scenarios import PAPER_SHAPES, generated_scenario_data, paper_scenario_data
from licm_swarm.supervisor.figures import oscillation

SIZES = (3, 4, 6, 9, 12, 16, 24)
GENERATORS = ("polygon", "line", "wedge", "grid")
GRAPHS = ("ring", "ring+leader", "complete", "star", "wheel", "knn3", "rgg")
GRAPH_SIZES = (6, 12)
FIELDS = ("paper", "empty", "scattered")
DOC = Path(__file__).resolve().parents[1] / "docs" / "graphs.md"


def graph_edges(kind: str, pts: np.ndarray, leader: int, seed: int = 0) -> list[tuple[int, int]]:
    """Undirected 0-based edges of a graph kind over the agents' desired positions ``pts``."""
    n = len(pts)
    others = [j for j in range(n) if j != leader]
    ring = [(i, (i + 1) % n) for i in range(n)]
    spokes = [(leader, j) for j in others]
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    if kind == "ring":
        return ring
    if kind == "ring+leader":
        return sorted({(min(a, b), max(a, b)) for a, b in ring + spokes})
    if kind == "complete":
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if kind == "star":
        return spokes
    if kind == "wheel":
        rim = [(others[i], others[(i + 1) % len(others)]) for i in range(len(others))]
        return sorted({(min(a, b), max(a, b)) for a, b in rim + spokes})
    if kind == "knn3":
        return sorted({(min(i, int(j)), max(i, int(j))) for i in range(n) for j in np.argsort(dist[i])[1:4]})
    if kind == "rgg":  # the smallest radius, from a seeded start, that connects the graph
        radius = float(np.random.default_rng(seed).uniform(1.6, 2.4))
        while True:
            edges = [(i, j) for i in range(n) for j in range(i + 1, n) if dist[i, j] <= radius]
            if _connected(n, edges):
                return edges
            radius *= 1.1
    raise ValueError(kind)


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    nbrs: dict[int, set[int]] = {i: set() for i in range(n)}
    for a, b in edges:
        nbrs[a].add(b)
        nbrs[b].add(a)
    seen, todo = {0}, [0]
    while todo:
        for y in nbrs[todo.pop()] - seen:
            seen.add(y)
            todo.append(y)
    return len(seen) == n


def field(kind: str, data: dict[str, Any], seed: int = 7) -> list[list[float]]:
    """Obstacles of a field: the paper's, none, or 8 seeded points between start and target that
    keep 1.5 clear of every start and of every place at the target (the formation can settle)."""
    if kind == "paper":
        return data["environment"]["obstacles"]
    if kind == "empty":
        return []
    target = np.array(data["environment"]["target"], dtype=float)
    offsets = np.array(data["agents"]["offsets"], dtype=float).T
    starts = np.array([p[:2] for p in data["agents"]["initial"]], dtype=float)
    keep_clear = np.concatenate([starts, target + offsets])
    rng = np.random.default_rng(seed)
    low, high = starts.min(axis=0), target
    out: list[list[float]] = []
    while len(out) < 8:
        p = rng.uniform(low, high)
        if np.linalg.norm(keep_clear - p, axis=1).min() >= 1.5:
            out.append(p.round(3).tolist())
    return out


@dataclass(frozen=True)
class Case:
    name: str
    data: dict[str, Any]


def _with(data: dict[str, Any], **sections: dict[str, Any]) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for name, values in sections.items():
        out[name] = {**out.get(name, {}), **values}
    return out


def k_max_for(data: dict[str, Any]) -> int:
    sc = validate(data)
    form = Formation.from_scenario(sc)
    d0 = float(np.linalg.norm(form.initial - (form.target + form.offsets), axis=1).max())
    return max(800, math.ceil(4 * d0 / sc.control.leader_speed))


def cases() -> Iterator[Case]:
    for shape in PAPER_SHAPES:
        yield Case(shape, paper_scenario_data(shape))
    for shape in GENERATORS:
        for n in SIZES:
            yield Case(f"{shape} {n}", generated_scenario_data(shape, n))
    for n in GRAPH_SIZES:
        base = generated_scenario_data("polygon", n)
        pts = np.array(base["agents"]["offsets"], dtype=float).T
        for kind in GRAPHS:
            edges = graph_edges(kind, pts, n - 1)
            agents = {k: v for k, v in base["agents"].items() if k not in ("adjacency", "edges")}
            agents["edges"] = [[i + 1, j + 1] for i, j in edges]
            with_graph = {**base, "agents": agents}
            for kind_of_field in FIELDS:
                env = {"obstacles": field(kind_of_field, with_graph), "target": base["environment"]["target"]}
                yield Case(f"polygon {n} {kind} / {kind_of_field}", {**with_graph, "environment": env})


@dataclass(frozen=True)
class Outcome:
    arrived: bool
    ticks: int
    k_max: int
    transit: float
    collisions: int
    oscillating: bool
    chatter: float


def run(case: Case, law: str = "licm") -> Outcome:
    data = _with(case.data, control={"law": law})
    k_max = k_max_for(data)
    scenario: Scenario = validate(_with(data, stop={"k_max": k_max}))
    form = Formation.from_scenario(scenario)
    records: list[engine.TickRecord] = []
    result = engine.run(scenario, on_tick=records.append)
    q = np.stack([r.q for r in records])
    alive = np.stack([r.alive for r in records])
    leader = np.array([r.leader for r in records])
    err = formation_errors_batch(q, form.offsets, leader, alive)
    inside = np.arange(len(q)) >= scenario.stop.transit_from
    transit = float(np.nanmax(err[inside])) if inside.any() else 0.0
    lim = scenario.limits
    gap = np.linalg.norm(q[:, :, None] - q[:, None, :], axis=3) + np.eye(form.n) * 1e9
    collisions = int((gap.min(axis=(1, 2)) < 2 * lim.agent_radius).sum())
    if len(form.obstacles):
        to_obstacle = np.linalg.norm(q[:, :, None] - form.obstacles[None, None], axis=3)
        collisions += int((to_obstacle.min(axis=(1, 2)) < lim.agent_radius + lim.obstacle_radius).sum())
    osc = oscillation(q, alive, lim.v_max, lim.dt)
    return Outcome(result.reason == "arrived", result.ticks, k_max, transit, collisions, bool(osc["oscillating"]),
                   float(osc["chatter_max"]))  # type: ignore[arg-type]


def table() -> str:
    rows = ["| formation | licm: arrived at / k_max | licm transit | licm chatter "
            "| paper: arrived at / k_max | paper transit | paper chatter |",
            "|---|---|---|---|---|---|---|"]
    for case in cases():
        cells = []
        for law in ("licm", "paper"):
            o = run(case, law)
            verdict = f"{o.ticks} / {o.k_max}" if o.arrived else f"**no** ({'oscillating' if o.oscillating else 'k_max'}) / {o.k_max}"
            if o.collisions:
                verdict += f", {o.collisions} collision ticks"
            cells += [verdict, f"{o.transit:.3f}", f"{o.chatter:.3f}"]
        rows.append(f"| {case.name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


BEGIN, END = "<!-- graph-family table: python -m tests.graph_family --write -->", "<!-- end of table -->"


def write(path: Path = DOC) -> None:
    text = path.read_text()
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{table()}{END}{tail}")


if __name__ == "__main__":  # pragma: no cover - regenerating the docs' table
    if sys.argv[1:] == ["--write"]:
        write()
    else:
        sys.stdout.write(table())
