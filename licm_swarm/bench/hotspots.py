"""Per-tick cost of each piece of the lockstep tick, measured in one process without Zenoh.

``python -m licm_swarm.bench.hotspots [--agents 6 24] [--ticks 300]``

One world (:class:`licm_swarm.world.node.World`, no session opened), N transport-free agent
brains and the supervisor's telemetry path run the tick's data path as the processes do (same
functions, same payloads), each piece timed with ``perf_counter``.  It follows the one-round tick
of commit 80cd99f (as in 4eea987): tick 0 is ``state(0)`` -> ``pose(0)`` (run once, untimed, through
``World._first_broadcasts``); every tick ``k`` then is the relay through the channel, ``rx(k)`` built
and encoded per agent (``World._send_ticks``), the agent's decode + ``on_rx`` + encode of ``cmd(k)``
(which carries its broadcast for ``k + 1``), the world's decode of the commands (``Inbox.offer``),
``_take_commands`` and ``_take_late_commands``, the telemetry (``World._telemetry_of``; the world
builds and publishes it during the next tick, the cost is the same), the supervisor's ``decode_telemetry``,
``RunWriter.record`` and ``LinkStats.add``, and the integration.  The first 50 ticks warm up
untimed; the "of which" rows are timed inside the real calls by thin wrappers.  Left out is Zenoh itself
(puts, the callback thread hop, the inbox's condition wake-ups), which the floor section measures.
This is a diagnostic: it calls internal APIs and may need updating with them.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    """Just what the world's ``Inbox.offer`` reads from a ``zenoh.Sample``."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(data)


class _Capture:
    """Stands in for a world publisher: keeps the last payload ``put``."""

    def __init__(self) -> None:
        self.data = b""

    def put(self, data: bytes) -> None:
        self.data = data


class _Loopback:
    """A tick-0 ``state`` publisher: the agent answers at once and its ``pose`` goes into the world's inbox."""

    def __init__(self, brain, world, wire) -> None:
        self.brain, self.world, self.wire = brain, world, wire

    def put(self, data: bytes) -> None:
        reply = self.brain.on_state(self.wire.decode(data, self.wire.StateMsg, self.brain.id))
        if reply is not None:
            self.world.inbox.offer(_Sample(self.world.keys.pose(self.brain.id), self.wire.encode_raw(reply)))


def measure(n: int, ticks: int = 300, warm: int = 150, warmup_ticks: int = 50) -> dict:
    import numpy as np

    from licm_swarm import engine, wire
    from licm_swarm.agent import node as agent_node
    from licm_swarm.agent.node import AgentBrain
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.monitor import LinkStats, decode_telemetry
    from licm_swarm.supervisor.results import RunWriter
    from licm_swarm.world import physics
    from licm_swarm.world.channel import Broadcast, LinkConditions
    from licm_swarm.world.node import World, _TickDone
    from licm_swarm.zsession import Endpoints

    sc = resolve(shape="polygon", agents=n, overrides=["stop.formation_tolerance=1e-9"])
    eng = engine.Engine(sc)
    for _ in range(warm):  # mid-run positions: the formation among the paper's obstacles
        eng.step()
    world = World(sc, "hotspots", Endpoints())
    world.q = eng.q.copy()
    world.heading = eng.heading.copy()
    world.alive[:] = True
    world.ever_alive[:] = True
    keys = world.keys
    brains = [AgentBrain(sc, a) for a in range(1, n + 1)]
    lim = sc.limits
    conditions = LinkConditions(n, sc.channel.loss, sc.channel.delay, sc.channel.jitter, sc.faults, sc.seed, None)
    cost: dict[str, float] = {}
    pc = time.perf_counter

    def add(name: str, t: float) -> None:
        cost[name] = cost.get(name, 0.0) + pc() - t

    # "of which" parts, timed inside the real calls (the wrappers cost two perf_counter calls)
    sensed_obstacles = world.sensed_obstacles

    def timed_sensing(alive, bodies):
        t = pc()
        out = sensed_obstacles(alive, bodies)
        add("world:   of which sensed_obstacles", t)
        return out

    world.sensed_obstacles = timed_sensing
    one_agent_command = agent_node.one_agent_command

    def timed_law(*args):
        t = pc()
        out = one_agent_command(*args)
        add("agent:   of which one_agent_command", t)
        return out

    for b in brains:
        inputs = b.inputs

        def timed_inputs(inputs=inputs):
            t = pc()
            out = inputs()
            add("agent:   of which inputs()", t)
            return out

        b.inputs = timed_inputs

    tmp = tempfile.TemporaryDirectory(prefix="licm-hotspots-")
    writer = RunWriter(Path(tmp.name) / "run", sc, mode="hotspots")
    links = LinkStats(n)
    rx_pubs = [_Capture() for _ in range(n)]
    world.pub_rx = rx_pubs
    world.pub_state = [_Loopback(b, world, wire) for b in brains]
    answered = delivered_total = 0
    agent_node.one_agent_command = timed_law
    try:
        # tick 0: state(0) -> pose(0), the first broadcasts (untimed)
        broadcasts = world._first_broadcasts(time.monotonic() + 5.0)
        if len(broadcasts) != n:
            raise RuntimeError(f"tick 0: {len(broadcasts)} of {n} first broadcasts")
        history: dict[int, dict] = {}
        for tick in range(warmup_ticks + ticks):
            if tick == warmup_ticks:  # first calls (imports, caches, pydantic) are not the steady state
                cost.clear()
                answered = delivered_total = 0
            # world: the radio
            t = pc()
            alive = world.alive.copy()
            leader = world.leader(alive)
            live = {i + 1 for i in np.flatnonzero(alive)}
            uplink_gaps, result, due = world._relay(tick, broadcasts, alive, conditions)
            add("world: relay (gaps, conditions, transmit, due)", t)
            # world: rx(k) to every live agent
            world.inbox.open("cmd", tick, live)
            t = pc()
            given = world._send_ticks(tick, alive, np.flatnonzero(world.ever_alive & ~alive), due)
            history[tick] = given
            history.pop(tick - 256, None)
            add("world: _send_ticks (sensing, build+encode N rx)", t)
            # agents: rx(k) -> cmd(k) carrying the broadcast for k + 1
            cmds_out = []
            for i, b in enumerate(brains):
                t = pc()
                msg = wire.decode_rx(rx_pubs[i].data, b.id)
                add("agent: decode rx", t)
                t = pc()
                reply = b.on_rx(msg)
                add("agent: on_rx (table, inputs, one_agent_command, next)", t)
                t = pc()
                cmds_out.append(wire.encode_raw(reply))
                add("agent: encode cmd", t)
            # world: the commands in (the subscriber callback), applied
            t = pc()
            for i, c in enumerate(cmds_out):
                world.inbox.offer(_Sample(keys.cmd(i + 1), c))
            add("world: Inbox.offer cmd (N, decode)", t)
            t = pc()
            cmds = dict(world.inbox.round.got)
            triggered = world._take_commands(cmds, alive)
            late_delivered, late_broadcasts = world._take_late_commands(history)
            missing = world._hold_missing(cmds, live)
            u = np.where(alive[:, None], world.u_hold, 0.0)
            done = _TickDone(tick, leader, world.q, u, alive, world.srm_active.copy(), triggered, result, cmds, given,
                             missing, 0.0, uplink_gaps, late_delivered, late_broadcasts)
            broadcasts = [Broadcast(a - 1, tick + 1, m.next[0], (m.next[1], m.next[2])) for a, m in sorted(cmds.items()) if m.next is not None]
            add("world: take commands, late, hold, next broadcasts", t)
            t = pc()
            tel_payload = world._telemetry_of(done)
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
            # world: integrate
            t = pc()
            world.q = physics.step(world.q, u, lim.dt, lim.v_max, alive)
            engine.stop_reached(world.q, world.form, leader, alive, sc.stop.arrival_tolerance, sc.stop.formation_tolerance)
            add("world: physics.step + stop_reached", t)
            answered += len(cmds)
            delivered_total += sum(len(g) for g in given.values())
            if missing or len(broadcasts) != n:
                raise RuntimeError(f"tick {tick}: agents {missing} did not answer")
        rejects = dict(world.inbox.rejects) | {f"agent {b.id}": sum(b.rejects.values()) for b in brains if b.rejects}
        if rejects:
            raise RuntimeError(f"rejected messages: {rejects}")
    finally:
        agent_node.one_agent_command = one_agent_command
        try:
            writer.close(True, "hotspots")
        except Exception:  # noqa: BLE001, S110 - the figures above matter, not this file
            pass
        tmp.cleanup()
    rows = []
    for name, seconds in cost.items():
        per_tick_us = seconds / ticks * 1e6
        who = name.split(":")[0]
        rows.append({"part": name, "process": who, "us_per_tick": round(per_tick_us, 1),
                     "us_per_tick_per_agent": round(per_tick_us / n, 1) if who == "agent" else None})
    order = [r["part"] for r in rows if "of which" not in r["part"]]
    # each "of which" row right under the part it belongs to
    parent = {"world:   of which sensed_obstacles": "world: _send_ticks (sensing, build+encode N rx)",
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
    except Exception as exc:  # noqa: BLE001 - internal APIs moved: say so in one line
        print(f"hotspots: the tick's internals changed ({type(exc).__name__}: {exc}); this diagnostic follows the "
              "one-round tick (rx -> cmd carrying the next broadcast) of commit 80cd99f and needs updating", file=sys.stderr)
        return 2
    from rich.table import Table

    from licm_swarm.bench.report import console

    c = console()
    for r in results:
        t = Table(title=f"N = {r['n']}: CPU per tick without Zenoh ({r['ticks']} ticks)", title_justify="left")
        for col in ("part", "us/tick", "us/tick/agent"):
            t.add_column(col, justify="left" if col == "part" else "right")
        for row in r["parts"]:
            t.add_row(row["part"], f"{row['us_per_tick']:.1f}", "" if row["us_per_tick_per_agent"] is None else f"{row['us_per_tick_per_agent']:.1f}")
        t.caption = "totals (us/tick): " + ", ".join(f"{k} {v:.0f}" for k, v in r["totals_us_per_tick"].items()) + \
            f"; each agent {r['agent_us_per_tick_each']:.0f}; deliveries per agent per tick {r['deliveries_per_agent_per_tick']:.2f}"
        c.print(t)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
