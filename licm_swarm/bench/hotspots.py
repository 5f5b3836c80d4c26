"""Per-tick cost of each piece of the lockstep tick, measured in one process without Zenoh.

``python -m licm_swarm.bench.hotspots [--agents 6 24] [--ticks 300]``

The transport-free world core (:class:`licm_swarm.world.core.WorldCore`), N transport-free agent
brains and the supervisor's telemetry path run the tick's data path as the processes do (same
functions, same payloads), each piece timed with ``perf_counter``.  Tick 0 is ``state(0)`` ->
``pose(0)`` (run once, untimed); every tick ``k`` then is the radio (``WorldCore.open_tick``),
``rx(k)`` built and encoded per agent (``WorldCore.send_rx``), the agent's decode + ``on_rx`` +
encode of ``cmd(k)`` (which carries its broadcast for ``k + 1``), the world's decode of the
commands (``wire.decode_cmd``, as its inbox does), ``WorldCore.close_tick`` (commands, hold,
integration, the stop rule), the telemetry (``WorldCore.take_telemetry``; the world builds and
publishes it during the next tick, the cost is the same), and the supervisor's
``decode_telemetry``, ``RunWriter.record`` and ``LinkStats.add``.  The first 50 ticks warm up
untimed; the "of which" rows are timed inside the real calls by thin wrappers.  Left out is Zenoh
itself (puts, the callback thread hop, the inbox's condition wake-ups), which the floor section
measures.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def measure(n: int, ticks: int = 300, warm: int = 150, warmup_ticks: int = 50) -> dict:
    from licm_swarm import engine, wire
    from licm_swarm.agent.node import AgentBrain
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.monitor import LinkStats, decode_telemetry
    from licm_swarm.supervisor.results import RunWriter
    from licm_swarm.world.core import WorldCore

    sc = resolve(shape="polygon", agents=n, overrides=["stop.formation_tolerance=1e-9"])
    eng = engine.Engine(sc)
    for _ in range(warm):  # mid-run positions: the formation among the paper's obstacles
        eng.step()
    world = WorldCore(sc)
    world.q = eng.q.copy()
    world.heading = eng.heading.copy()
    world.apply_membership([world.set_alive(a, True) for a in range(1, n + 1)], -1)
    brains = [AgentBrain(sc, a) for a in range(1, n + 1)]
    cost: dict[str, float] = {}
    pc = time.perf_counter

    def add(name: str, t: float) -> None:
        cost[name] = cost.get(name, 0.0) + pc() - t

    # "of which" parts, timed inside the real calls (the wrappers cost two perf_counter calls)
    sensed_obstacles = world.sensed_obstacles

    def timed_sensing(alive: Any, bodies: Any) -> Any:  # a wrapper of WorldCore.sensed_obstacles
        t = pc()
        out = sensed_obstacles(alive, bodies)
        add("world:   of which sensed_obstacles", t)
        return out

    world.sensed_obstacles = timed_sensing  # type: ignore[method-assign]
    for b in brains:
        command = b.law.command

        def timed_law(view: Any, state: Any, command: Any = command) -> Any:  # a wrapper of the law's per-agent form
            t = pc()
            out = command(view, state)
            add("agent:   of which one_agent_command", t)
            return out

        b.law.command = timed_law  # type: ignore[method-assign]
        inputs = b.inputs

        def timed_inputs(inputs: Any = inputs) -> Any:  # a wrapper of AgentBrain.inputs
            t = pc()
            out = inputs()
            add("agent:   of which inputs()", t)
            return out

        b.inputs = timed_inputs  # type: ignore[method-assign]

    tmp = tempfile.TemporaryDirectory(prefix="licm-hotspots-")
    writer = RunWriter(Path(tmp.name) / "run", sc, mode="hotspots")
    links = LinkStats(n, Path(tmp.name) / "run" / ".spill" / "links")
    answered = delivered_total = 0
    try:
        # tick 0: state(0) -> pose(0), the first broadcasts (untimed)
        poses = {}
        for i, payload in world.state_messages():
            reply = brains[i].on_state(wire.decode(payload, wire.StateMsg, i + 1))
            if reply is not None:
                poses[i + 1] = wire.decode(wire.encode_raw(reply), wire.PoseMsg, i + 1)
        if len(world.first_poses(poses)) != n:
            raise RuntimeError(f"tick 0: {len(poses)} of {n} first broadcasts")
        world.running = True
        rx: list[tuple[int, bytes]] = []  # the rx messages of the tick, as (index, payload)

        def collect(i: int, payload: bytes) -> None:
            rx.append((i, payload))

        for tick in range(warmup_ticks + ticks):
            if tick == warmup_ticks:  # first calls (imports, caches, pydantic) are not the steady state
                cost.clear()
                answered = delivered_total = 0
            # world: the radio
            t = pc()
            opened = world.open_tick()
            if opened is None:
                raise RuntimeError(f"tick {tick}: no leader")
            add("world: open_tick (leader, gaps, conditions, transmit, due)", t)
            # world: rx(k) to every live agent
            t = pc()
            rx.clear()
            given = world.send_rx(opened, collect)
            add("world: send_rx (sensing, build+encode N rx)", t)
            # agents: rx(k) -> cmd(k) carrying the broadcast for k + 1
            cmds_out = []
            for i, payload in rx:
                b = brains[i]
                t = pc()
                msg = wire.decode_rx(payload, b.id)
                add("agent: decode rx", t)
                t = pc()
                reply = b.on_rx(msg)
                assert reply is not None
                add("agent: on_rx (table, inputs, one_agent_command, next)", t)
                t = pc()
                cmds_out.append((b.id, wire.encode_raw(reply)))
                add("agent: encode cmd", t)
            # world: the commands in (the inbox's decode), then the tick closed
            t = pc()
            cmds = {a: wire.decode_cmd(c, a) for a, c in cmds_out}
            add("world: decode cmd (N)", t)
            t = pc()
            world.close_tick(cmds)
            add("world: close_tick (commands, hold, physics.step, stop rule)", t)
            t = pc()
            tel_payload = world.take_telemetry()
            assert tel_payload is not None
            add("world: telemetry (confirmations, heading, encode)", t)
            # supervisor
            t = pc()
            tel = decode_telemetry(tel_payload, n)
            add("supervisor: decode_telemetry", t)
            t = pc()
            writer.record(tel.record)
            add("supervisor: RunWriter.record (CSV, contacts)", t)
            t = pc()
            links.add(tel)
            add("supervisor: LinkStats.add", t)
            answered += len(cmds)
            delivered_total += sum(len(g) for g in given.values())
            if world.missing or len(world.broadcasts) != n:
                raise RuntimeError(f"tick {tick}: agents {world.missing} did not answer")
        rejects = dict(world.rejects) | {f"agent {b.id}": sum(b.rejects.values()) for b in brains if b.rejects}
        if rejects:
            raise RuntimeError(f"rejected messages: {rejects}")
    finally:
        with contextlib.suppress(Exception):  # the figures above matter, not this file
            writer.close(True, "hotspots")
        tmp.cleanup()
    rows: list[dict[str, Any]] = []
    for name, seconds in cost.items():
        per_tick_us = seconds / ticks * 1e6
        who = name.split(":")[0]
        rows.append({"part": name, "process": who, "us_per_tick": round(per_tick_us, 1),
                     "us_per_tick_per_agent": round(per_tick_us / n, 1) if who == "agent" else None})
    order = [r["part"] for r in rows if "of which" not in r["part"]]
    # each "of which" row right under the part it belongs to
    parent = {"world:   of which sensed_obstacles": "world: send_rx (sensing, build+encode N rx)",
              "agent:   of which inputs()": "agent: on_rx (table, inputs, one_agent_command, next)",
              "agent:   of which one_agent_command": "agent: on_rx (table, inputs, one_agent_command, next)"}
    for child in ("agent:   of which inputs()", "agent:   of which one_agent_command", "world:   of which sensed_obstacles"):
        if child in cost:
            order.insert(order.index(parent[child]) + 1, child)
    rows.sort(key=lambda r: order.index(r["part"]))
    totals: collections.Counter[str] = collections.Counter()
    for r in rows:
        if "of which" not in r["part"]:
            totals[r["process"]] += r["us_per_tick"]
    return {"n": n, "ticks": ticks, "parts": rows, "totals_us_per_tick": {k: round(v, 1) for k, v in totals.items()},
            "agent_us_per_tick_each": round(totals["agent"] / n, 1),
            "deliveries_per_agent_per_tick": round(delivered_total / ticks / n, 2), "cmds": answered}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench.hotspots", description=__doc__)
    p.add_argument("--agents", "-n", type=int, nargs="+", default=[6, 24])
    p.add_argument("--ticks", type=int, default=300)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    try:
        results = [measure(n, args.ticks) for n in args.agents]
    except (RuntimeError, AttributeError, TypeError) as exc:  # the core's API moved: say so in one line
        print(f"hotspots: the tick's pieces changed ({type(exc).__name__}: {exc}); this diagnostic drives "
              "world/core.py WorldCore and needs updating with it", file=sys.stderr)
        return 2
    from rich.table import Table

    from licm_swarm.bench.report import console

    c = console()
    for r in results:
        t = Table(title=f"N = {r['n']}: CPU per tick without Zenoh ({r['ticks']} ticks)", title_justify="left")
        for col in ("part", "us/tick", "us/tick/agent"):
            t.add_column(col, justify="left" if col == "part" else "right")
        for row in r["parts"]:
            each = row["us_per_tick_per_agent"]
            t.add_row(row["part"], f"{row['us_per_tick']:.1f}", "" if each is None else f"{each:.1f}")
        t.caption = "totals (us/tick): " + ", ".join(f"{k} {v:.0f}" for k, v in r["totals_us_per_tick"].items()) + \
            f"; each agent {r['agent_us_per_tick_each']:.0f}; deliveries per agent per tick {r['deliveries_per_agent_per_tick']:.2f}"
        c.print(t)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
