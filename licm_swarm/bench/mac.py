"""The run key's cost per tick (licm_swarm/auth.py): ``python -m licm_swarm.bench.mac [--agents 6]``.

Two figures, each measured with and without the MAC in alternation (pairs), medians printed:

- ``cpu``: the MAC work of one tick in one process, no transport: the world tags N ``rx`` and
  one telemetry map and checks N ``cmd``; the agents check their ``rx`` and tag their ``cmd`` -
  4N + 2 keyed BLAKE2b over the payloads of a real tick (with: the tags and checks; without: the
  same loop with the payload bytes copied instead);
- ``wire``: one tick's messages (N ``rx``, N ``cmd``, one telemetry) put from one Zenoh session
  and taken by another over loopback, until the last one is in: with the tag in the attachment
  and checked by the receiver, against the same puts bare.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time

from licm_swarm import auth, wire
from licm_swarm.zsession import Endpoints, free_port, open_session


def tick_messages(n: int) -> list[tuple[str, bytes]]:
    """(key, payload) of one tick's rx, cmd and telemetry at n agents, with the real encoders."""
    keys = wire.Keys("bench-mac")
    out = []
    rows = [wire.pack_row([j, 100, 101, 1.0 + j, 2.0 - j]) for j in range(1, n)]
    for i in range(1, n + 1):
        out.append((keys.rx(i), wire.encode_rx_rows(i, 100, [1.0 * i, 2.0], [[5.0, 5.0]], rows)))
        out.append((keys.cmd(i), wire.encode_cmd(i, 100, (0.1, 0.2), False, False, [], {}, (101, 1.1, 2.2, time.time()))))
    grids = {g.name: bytes(g.size(n)) for g in wire.TELEMETRY_GRIDS}
    out.append((keys.telemetry, wire.telemetry_message([wire.encode_telemetry(100, n, n - 1, grids, [], 1.0, 0, 0)])))
    return out


def cpu_tick(a: auth.Auth, msgs: list[tuple[str, bytes]], ticks: int, mac: bool) -> float:
    """Seconds per tick of the MAC work (the sender's tag and the receiver's check of each message)."""
    t0 = time.perf_counter()
    for _ in range(ticks):
        for key, payload in msgs:
            if mac:
                a.verify(key, payload, a.tag(key, payload))
            else:
                bytes(payload)
    return (time.perf_counter() - t0) / ticks


def wire_tick(msgs: list[tuple[str, bytes]], ticks: int, mac: bool) -> float:
    """Seconds per tick to put one tick's messages and take them all on the other side."""
    port = free_port()
    a = auth.Auth(auth.new_key())
    got = threading.Semaphore(0)
    bad = [0]
    with open_session(Endpoints("peer", listen=(f"tcp/127.0.0.1:{port}",))) as rx, \
            open_session(Endpoints("peer", connect=(f"tcp/127.0.0.1:{port}",))) as tx:

        def on(sample: object) -> None:
            if mac and not a.sample_ok(sample):
                bad[0] += 1
            got.release()

        sub = rx.declare_subscriber("licm/bench-mac/**", on)
        pubs = {key: tx.declare_publisher(key) for key, _ in msgs}
        tagged = {key: auth.Publisher(p, a) for key, p in pubs.items()}
        time.sleep(0.3)  # the subscriber known to the publisher's session
        send = tagged if mac else pubs
        t0 = time.perf_counter()
        for _ in range(ticks):
            for key, payload in msgs:
                send[key].put(payload)
            for _ in msgs:
                got.acquire()
        per_tick = (time.perf_counter() - t0) / ticks
        sub.undeclare()
    if bad[0]:
        raise RuntimeError(f"{bad[0]} messages did not verify")
    return per_tick


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench.mac", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", type=int, default=6)
    p.add_argument("--ticks", type=int, default=2000, help="ticks per measurement")
    p.add_argument("--pairs", type=int, default=5, help="with/without pairs, alternating")
    args = p.parse_args(argv)
    msgs = tick_messages(args.agents)
    a = auth.Auth(auth.new_key())
    sizes = sorted({len(m) for _, m in msgs})
    print(f"{args.agents} agents: {len(msgs)} messages a tick ({sizes[0]}-{sizes[-1]} bytes), {args.pairs} pairs of {args.ticks} ticks")
    for name, fn in (("cpu", lambda mac: cpu_tick(a, msgs, args.ticks, mac)), ("wire", lambda mac: wire_tick(msgs, args.ticks, mac))):
        with_, without = [], []
        for _ in range(args.pairs):
            with_.append(fn(True))
            without.append(fn(False))
        w, wo = statistics.median(with_) * 1e6, statistics.median(without) * 1e6
        print(f"{name:5s} per tick: with MAC {w:8.1f} us, without {wo:8.1f} us, cost {w - wo:+7.1f} us "
              f"(with {', '.join(f'{x * 1e6:.0f}' for x in with_)}; without {', '.join(f'{x * 1e6:.0f}' for x in without)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
