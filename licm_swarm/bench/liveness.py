"""Failure detection: SIGKILL a process holding a liveliness token, time until another session sees it go.

The hub (this process) is a listening peer with a liveliness subscriber; each victim is a child
peer that connects to it (listening on ``tcp/127.0.0.1:0``, as an agent does), declares
``bench/<run>/alive/x`` and sleeps.  Once the hub sees the token, it sends SIGKILL and measures
the time until the DELETE sample arrives.

Run as a module, this file is the victim: ``python -m licm_swarm.bench.liveness --connect EP --key K``.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import threading
import time
import uuid
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

HOST = "127.0.0.1"


def _victim(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench.liveness")
    p.add_argument("--connect", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--mode", default="peer")
    args = p.parse_args(argv)
    from licm_swarm.proc import become_supervised_child
    from licm_swarm.zsession import Endpoints, open_session

    become_supervised_child()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    listen = (f"tcp/{HOST}:0",) if args.mode == "peer" else ()
    with open_session(Endpoints(args.mode, (args.connect,), listen)) as session:
        token = session.liveliness().declare_token(args.key)
        try:
            while True:
                time.sleep(3600)
        finally:
            token.undeclare()
    return 0


class _Watch:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.up: dict[str, float] = {}
        self.down: dict[str, float] = {}

    def on_token(self, sample: zenoh.Sample) -> None:  # tiny: timestamp, store, notify
        t = time.perf_counter()
        import zenoh

        key = str(sample.key_expr)
        with self.cond:
            (self.up if sample.kind == zenoh.SampleKind.PUT else self.down)[key] = t
            self.cond.notify_all()

    def wait(self, table: dict[str, float], key: str, timeout: float) -> float | None:
        with self.cond:
            self.cond.wait_for(lambda: key in table, timeout)
            return table.get(key)


def measure(kills: int = 20, mode: str = "peer", timeout: float = 30.0) -> dict:
    """Median and max SIGKILL -> DELETE latency (ms) over ``kills`` victims; every victim is gone on return."""
    from licm_swarm.bench.floor import child_env
    from licm_swarm.bench.procs import group, wait_gone
    from licm_swarm.zsession import Endpoints, free_port, open_session

    run = uuid.uuid4().hex[:10]
    hub = f"tcp/{HOST}:{free_port(HOST)}"
    hub_ep = Endpoints("router" if mode == "client" else "peer", listen=(hub,))
    watch = _Watch()
    lat_ms: list[float] = []
    missed = 0
    pids: list[int] = []
    env = child_env()
    with open_session(hub_ep) as session, group() as g:
        sub = session.liveliness().declare_subscriber(f"bench/{run}/alive/**", watch.on_token, history=True)
        try:
            for i in range(kills):
                key = f"bench/{run}/alive/x{i}"  # one key per victim: no confusion with a late DELETE
                victim = g.python("licm_swarm.bench.liveness", "--connect", hub, "--key", key, "--mode", mode, env=env)
                pids.append(victim.pid)
                if watch.wait(watch.up, key, timeout) is None:
                    raise RuntimeError(f"liveness: victim {i} never declared its token")
                time.sleep(0.05)  # let the session settle (gossip, other links)
                t_kill = time.perf_counter()
                os.kill(victim.pid, signal.SIGKILL)
                t_down = watch.wait(watch.down, key, timeout)
                victim.wait(timeout=5)
                if t_down is None:
                    missed += 1
                else:
                    lat_ms.append((t_down - t_kill) * 1e3)
                wait_gone(victim.pid, 5)
        finally:
            sub.undeclare()
    if not lat_ms:
        raise RuntimeError("liveness: no DELETE ever seen")
    return {"kills": kills, "mode": mode, "median_ms": statistics.median(lat_ms), "max_ms": max(lat_ms), "min_ms": min(lat_ms),
            "missed": missed, "samples_ms": [round(x, 3) for x in lat_ms], "pids": pids}


if __name__ == "__main__":
    sys.exit(_victim())
