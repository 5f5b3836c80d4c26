"""Per-tick cost of each piece of the lockstep tick, measured in one process without Zenoh.

``python -m licm_swarm.bench.hotspots [--agents 6 24] [--ticks 300]``

One world (:class:`licm_swarm.world.node.World`, no session opened), N transport-free agent
brains and the supervisor's telemetry path run the tick's data path exactly as the processes do
(same functions, same payloads), each piece timed with ``perf_counter``.  It follows the
two-round tick (state -> pose, rx -> cmd) of commit 3894fb0.  What is left out is
Zenoh itself (puts, the callback thread hop, the inbox's condition wake-ups), which the floor
section measures.  This is a diagnostic: it calls internal APIs and may need updating with them.
"""

from __future__ import annotations

import argparse
import collections
import inspect
import json
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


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


def measure(n: int, ticks: int = 300, warm: int = 150) -> dict:
    import numpy as np

    from licm_swarm import engine, wire
    from licm_swarm.agent.control import licm_commands
    from licm_swarm.agent.node import AgentBrain
    from licm_swarm.scenarios import resolve
    from licm_swarm.supervisor.monitor import LinkStats, decode_telemetry
    from licm_swarm.supervisor.results import RunWriter
    from licm_swarm.world import physics
    from licm_swarm.world.channel import Broadcast, LinkConditions
    from licm_swarm.world.node import World
    from licm_swarm.zsession import Endpoints

    sc = resolve(shape="polygon", agents=n, overrides=["stop.formation_tolerance=1e-9"])
    eng = engine.Engine(sc)
    for _ in range(warm):  # mid-run positions: the formation among the paper's obstacles
        eng.step()
    world = World(sc, "hotspots", Endpoints())
    world.q = eng.q.copy()
    world.alive[:] = True
    world.ever_alive[:] = True
    keys = world.keys
    brains = [AgentBrain(sc, a) for a in range(1, n + 1)]
    for b in brains:
        b.tick = -1
    lim = sc.limits
    conditions = LinkConditions(n, sc.channel.loss, sc.channel.delay, sc.channel.jitter, sc.faults, sc.seed, None)
    cost: collections.Counter[str] = collections.Counter()

    @contextmanager
    def timed(name: str) -> Iterator[None]:
        t = time.perf_counter()
        yield
        cost[name] += time.perf_counter() - t

    tmp = tempfile.TemporaryDirectory(prefix="licm-hotspots-")
    writer = RunWriter(Path(tmp.name) / "run", sc, mode="hotspots")
    links = LinkStats(n)
    leader = world.form.leader
    bodies = np.zeros(0, dtype=np.int64)
    vectorised_sensing = next(iter(inspect.signature(world.sensed_obstacles).parameters)) == "alive"
    try:
        for tick in range(ticks):
            alive = world.alive.copy()
            waited = set(range(1, n + 1))
            # world 1: state messages
            with timed("world: sensed_obstacles (N agents)"):
                if vectorised_sensing:  # sensed_obstacles(alive, bodies) -> {agent index: [[x, y], ...]}
                    sensed = world.sensed_obstacles(alive, bodies)
                    obs = [sensed.get(i, []) for i in range(n)]
                else:  # sensed_obstacles(q_i, bodies) -> [[x, y], ...], one agent per call
                    obs = [world.sensed_obstacles(world.q[i], bodies) for i in range(n)]
            with timed("world: encode state (N msgpack)"):
                states = [wire.encode_raw({"v": 1, "kind": "state", "id": i + 1, "k": tick,
                                           "q": [float(world.q[i, 0]), float(world.q[i, 1])], "obs": obs[i]}) for i in range(n)]
            # agents 1: state -> pose
            poses_out = []
            for i, b in enumerate(brains):
                with timed("agent: decode state (pydantic)"):
                    msg = wire.decode(states[i], wire.StateMsg, b.id)
                with timed("agent: on_state"):
                    reply = b.on_state(msg)
                with timed("agent: encode pose"):
                    poses_out.append(wire.encode_raw(reply))
            # world 2: poses in (callback), channel
            world.inbox.open("pose", tick, waited)
            with timed("world: Inbox.offer pose (N, pydantic)"):
                for i, p in enumerate(poses_out):
                    world.inbox.offer(_Sample(keys.pose(i + 1), p))
            poses = dict(world.inbox.round.got)
            with timed("world: channel (conditions, transmit, due)"):
                broadcasts = [Broadcast(a - 1, m.k, m.seq, m.q) for a, m in sorted(poses.items())]
                loss, delay = conditions.at(tick)
                result = world.channel.transmit(tick, broadcasts, world.q, alive, lim.rho_com, loss, delay)
                due = world.channel.due(tick)
            with timed("world: encode rx (N msgpack)"):
                sent_rx = {}
                rxs = []
                for i in range(n):
                    items = due.get(i, [])
                    sent_rx[i] = {(bb.sender, bb.seq): bb.tick for bb in items}
                    rxs.append(wire.encode_raw({"v": 1, "kind": "rx", "id": i + 1, "k": tick,
                                                "poses": [[bb.sender + 1, bb.tick, bb.seq, bb.q[0], bb.q[1]] for bb in items]}))
            # agents 2: rx -> cmd
            cmds_out = []
            for i, b in enumerate(brains):
                with timed("agent: decode rx (pydantic)"):
                    msg = wire.decode(rxs[i], wire.RxMsg, b.id)
                with timed("agent: on_rx (table, inputs, licm_commands)"):
                    reply = b.on_rx(msg)
                with timed("agent: encode cmd"):
                    cmds_out.append(wire.encode_raw(reply))
            # the control law alone, on the same inputs (a second call: state is not kept)
            for b in brains:
                inputs = b.inputs()
                with timed("agent:   of which licm_commands"):
                    licm_commands(inputs, b.srm, b.params)
                with timed("agent:   of which inputs()"):
                    b.inputs()
            # world 3: cmds in, apply, telemetry, integrate
            world.inbox.open("cmd", tick, waited)
            with timed("world: Inbox.offer cmd (N, pydantic)"):
                for i, c in enumerate(cmds_out):
                    world.inbox.offer(_Sample(keys.cmd(i + 1), c))
            cmds = dict(world.inbox.round.got)
            with timed("world: apply cmds, bookkeeping"):
                delivered = np.zeros((n, n), dtype=np.uint8)
                age = np.full((n, n), -1, dtype=np.int32)
                triggered = np.zeros(n, dtype=bool)
                for a, m in cmds.items():
                    i = a - 1
                    world.u_hold[i] = m.u
                    world.srm_active[i] = m.srm
                    triggered[i] = m.trig
                    table = sent_rx.get(i, {})
                    for sender1, seq in m.rx:
                        st = table.get((sender1 - 1, seq))
                        if st is not None:
                            delivered[sender1 - 1, i] += 1
                            age[sender1 - 1, i] = tick - st
                u = np.where(alive[:, None], world.u_hold, 0.0)
                world.heading = engine.update_heading(world.heading, u)
            with timed("world: encode telemetry"):
                tel_payload = world._telemetry(tick, leader, u, alive, triggered, result, delivered, age, [], 0.0, np.zeros(n, np.int64))
            with timed("world: physics.step + stop_reached"):
                world.q = physics.step(world.q, u, lim.dt, lim.v_max, alive)
                engine.stop_reached(world.q, world.form, leader, alive, sc.stop.arrival_tolerance, sc.stop.formation_tolerance)
            # supervisor
            with timed("supervisor: decode_telemetry"):
                tel = decode_telemetry(tel_payload, n)
            with timed("supervisor: RunWriter.record (CSV, contacts)"):
                writer.record(tel.record)
            with timed("supervisor: LinkStats.add"):
                links.add(tel)
    finally:
        try:
            writer.close(True, "hotspots")
        except Exception:  # noqa: BLE001 - the figures above matter, not this file
            pass
        tmp.cleanup()
    rows = []
    for name, seconds in cost.items():
        per_tick_us = seconds / ticks * 1e6
        who = name.split(":")[0]
        rows.append({"part": name, "process": who, "us_per_tick": round(per_tick_us, 1),
                     "us_per_tick_per_agent": round(per_tick_us / n, 1) if who == "agent" else None})
    totals = collections.Counter()
    for r in rows:
        if not r["part"].startswith("agent:   of which"):
            totals[r["process"]] += r["us_per_tick"]
    return {"n": n, "ticks": ticks, "parts": rows, "totals_us_per_tick": {k: round(v, 1) for k, v in totals.items()},
            "agent_us_per_tick_each": round(totals["agent"] / n, 1)}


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
              "two-round tick (state -> pose, rx -> cmd) of commit 3894fb0 and needs updating", file=sys.stderr)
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
            f"; each agent {r['agent_us_per_tick_each']:.0f}"
        c.print(t)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
