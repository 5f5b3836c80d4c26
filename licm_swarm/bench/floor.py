"""Zenoh floor: the fastest tick barrier Zenoh allows between Python processes on this machine.

One publisher process puts a tick number on ``bench/<run>/tick``; each of N answering processes
echoes it on ``bench/<run>/reply/<i>``; the publisher waits for all N replies (callback counts,
main loop waits on a condition, as the world's inbox does), then sends the next tick.  Nothing
else runs: no msgpack, no validation, no physics.  Each round of the emulator's tick (world ->
every agent -> world) costs at least one such barrier: a tick of two rounds (state -> pose,
rx -> cmd) can reach at most about half the floor, a one-round tick the floor itself.

Run as a module, this file is the child processes themselves::

    python -m licm_swarm.bench.floor publish --run R --n N --mode peer --listen tcp/127.0.0.1:P ...
    python -m licm_swarm.bench.floor answer  --run R --id I --mode peer --connect tcp/127.0.0.1:P ...

Topologies, as ``licm-swarm up`` builds them: ``peer`` (publisher a listening peer, answerers
peers that connect to it and listen on ``tcp/127.0.0.1:0``) and ``router`` (publisher in router
mode, answerers clients).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    import zenoh

HOST = "127.0.0.1"


def endpoints(topology: str, hub: str) -> tuple[list[str], list[str]]:
    """Command-line flags of the publisher and of an answerer for ``topology``."""
    if topology == "peer":
        return ["--mode", "peer", "--listen", hub], ["--mode", "peer", "--connect", hub, "--listen", f"tcp/{HOST}:0"]
    if topology == "router":
        return ["--mode", "router", "--listen", hub], ["--mode", "client", "--connect", hub]
    raise ValueError(f"topology {topology!r}: use peer or router")


# ------------------------------------------------------------------------------------------------
# the child processes


def _session(args: argparse.Namespace) -> zenoh.Session:
    from licm_swarm.zsession import Endpoints, open_session

    return open_session(Endpoints(args.mode, tuple(args.connect), tuple(args.listen)))


def _handler(fn: Callable[[zenoh.Sample], None], callbacks: str) -> Any:
    """``indirect`` (zenoh-python's default, what the emulator uses): the callback runs in a Python
    thread fed by the network thread; ``direct``: in the network thread itself (one thread hop less)."""
    if callbacks == "indirect":
        return fn
    import zenoh

    return zenoh.handlers.Callback(fn, indirect=False)


def _answer(args: argparse.Namespace) -> int:
    with _session(args) as session:
        pub = session.declare_publisher(f"bench/{args.run}/reply/{args.id}")

        def on_tick(sample: zenoh.Sample) -> None:  # tiny: echo the payload, nothing else
            pub.put(sample.payload)

        sub = session.declare_subscriber(f"bench/{args.run}/tick", _handler(on_tick, args.callbacks))
        token = session.liveliness().declare_token(f"bench/{args.run}/alive/{args.id}")  # last: subscriber is visible
        try:
            while True:
                time.sleep(3600)
        finally:
            token.undeclare()
            sub.undeclare()
    return 0


class _Barrier:
    """Counts replies to the tick in flight (from Zenoh callbacks); the main loop waits on it."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.cond = threading.Condition()
        self.tick = -1
        self.count = 0
        self.stray = 0

    def on_reply(self, sample: zenoh.Sample) -> None:  # tiny: decode 8 bytes, count, maybe notify
        k = int.from_bytes(sample.payload.to_bytes(), "little")
        with self.cond:
            if k != self.tick:
                self.stray += 1
                return
            self.count += 1
            if self.count == self.n:
                self.cond.notify()

    def open(self, tick: int) -> None:
        with self.cond:
            self.tick, self.count = tick, 0

    def wait(self, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.count >= self.n, timeout)


def _publish(args: argparse.Namespace) -> int:
    import zenoh

    n = args.n
    barrier = _Barrier(n)
    up: set[str] = set()
    up_cond = threading.Condition()

    def on_alive(sample: zenoh.Sample) -> None:
        with up_cond:
            (up.add if sample.kind == zenoh.SampleKind.PUT else up.discard)(str(sample.key_expr))
            up_cond.notify()

    t_open = time.monotonic()
    with _session(args) as session:
        sub = session.declare_subscriber(f"bench/{args.run}/reply/*", _handler(barrier.on_reply, args.callbacks))
        alive = session.liveliness().declare_subscriber(f"bench/{args.run}/alive/*", on_alive, history=True)
        pub = session.declare_publisher(f"bench/{args.run}/tick")
        try:
            with up_cond:
                ready = up_cond.wait_for(lambda: len(up) >= n, args.startup_timeout)
            if not ready:
                print(json.dumps({"error": f"only {len(up)} of {n} answerers came up"}), flush=True)
                return 1
            startup_s = time.monotonic() - t_open
            timeouts = 0
            tick = 0

            def one_tick() -> bool:
                nonlocal tick
                barrier.open(tick)
                pub.put(tick.to_bytes(8, "little"))
                ok = barrier.wait(args.tick_timeout)
                tick += 1
                return ok

            for _ in range(args.warmup):
                timeouts += not one_tick()
            lat: list[float] = []
            print("T0", flush=True)  # the benchmark reads the answerers' CPU time now and at the end
            cpu0 = time.process_time()
            t0 = time.perf_counter()
            end = t0 + args.duration if args.duration > 0 else math.inf
            period = 1.0 / args.rate if args.rate > 0 else 0.0
            next_tick = t0
            overruns = 0
            while (args.ticks <= 0 or len(lat) < args.ticks) and time.perf_counter() < end:
                t = time.perf_counter()
                timeouts += not one_tick()
                lat.append(time.perf_counter() - t)
                if period:  # fixed rate, as the realtime clock: sleep to the next tick, count ticks that start late
                    next_tick += period
                    pause = next_tick - time.perf_counter()
                    if pause > 0:
                        time.sleep(pause)
                    else:
                        overruns += 1
            elapsed = time.perf_counter() - t0
            cpu = time.process_time() - cpu0
        finally:
            alive.undeclare()
            sub.undeclare()
    lat.sort()

    def q(p: float) -> float:
        return lat[min(len(lat) - 1, int(p * len(lat)))] * 1e3

    print(json.dumps({
        "ticks": len(lat), "seconds": elapsed, "ticks_per_s": len(lat) / elapsed if elapsed > 0 else None,
        "p50_ms": q(0.5), "p99_ms": q(0.99), "max_ms": lat[-1] * 1e3, "timeouts": timeouts, "stray_replies": barrier.stray,
        "startup_s": startup_s, "publisher_cpu_ms_per_tick": cpu * 1e3 / len(lat) if lat else None,
        **({"rate_hz": args.rate, "overruns": overruns,
            # the realtime world waits 0.45 of a period for the poses and until 0.95 for the commands:
            # a barrier slower than these would be a late pose round / a late command round there
            "over_045_period": sum(x > 0.45 * period for x in lat), "over_095_period": sum(x > 0.95 * period for x in lat),
            "real_time_factor": len(lat) * period / elapsed if elapsed > 0 else None} if period else {}),
    }), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench.floor")
    p.add_argument("role", choices=["publish", "answer"])
    p.add_argument("--run", required=True)
    p.add_argument("--id", type=int, default=0)
    p.add_argument("--n", type=int, default=1)
    p.add_argument("--mode", default="peer")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--ticks", type=int, default=0, help="timed ticks (0: until --duration)")
    p.add_argument("--duration", type=float, default=0.0, help="timed seconds (0: until --ticks)")
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--tick-timeout", type=float, default=2.0)
    p.add_argument("--startup-timeout", type=float, default=120.0)
    p.add_argument("--callbacks", choices=["indirect", "direct"], default="indirect")
    p.add_argument("--rate", type=float, default=0.0, help="ticks per second (0: as fast as the barrier goes)")
    args = p.parse_args(argv)
    from licm_swarm.proc import become_supervised_child

    become_supervised_child()  # die with the benchmark (PR_SET_PDEATHSIG)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind the `with`: the session closes
    return _publish(args) if args.role == "publish" else _answer(args)


# ------------------------------------------------------------------------------------------------
# the measurement (benchmark side)


def child_env() -> dict[str, str]:
    from licm_swarm.proc import ENV_SUPERVISED

    return {**os.environ, ENV_SUPERVISED: str(os.getpid()), "PYTHONUNBUFFERED": "1"}


def measure(n: int, topology: str = "peer", *, duration: float = 0.0, ticks: int = 0, warmup: int = 100,
            startup_timeout: float = 120.0, callbacks: str = "indirect", rate: float = 0.0) -> dict:
    """Ticks/s of the barrier with ``n`` answering processes; every child is gone on return."""
    from licm_swarm.bench.procs import group
    from licm_swarm.zsession import free_port

    if duration <= 0 and ticks <= 0:
        raise ValueError("give duration or ticks")
    run = uuid.uuid4().hex[:10]
    hub = f"tcp/{HOST}:{free_port(HOST)}"
    pub_args, ans_args = endpoints(topology, hub)
    env = child_env()
    module = "licm_swarm.bench.floor"
    with group() as g:
        pub = g.python(module, "publish", "--run", run, "--n", str(n), *pub_args, "--duration", str(duration),
                       "--ticks", str(ticks), "--warmup", str(warmup), "--startup-timeout", str(startup_timeout), "--callbacks", callbacks,
                       "--rate", str(rate),
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
        for i in range(1, n + 1):
            g.python(module, "answer", "--run", run, "--id", str(i), *ans_args, "--callbacks", callbacks, env=env)
        limit = startup_timeout + (duration if duration > 0 else 600.0) + 60.0
        answerers = [p.pid for p in g.popens[1:]]
        lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()

        def read() -> None:
            assert pub.stdout is not None
            for line in pub.stdout:
                lines.put(line.strip())
            lines.put(None)

        threading.Thread(target=read, daemon=True).start()
        end = time.monotonic() + limit
        cpu0 = cpu1 = None
        result = None
        while True:
            try:
                line = lines.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty as exc:
                raise RuntimeError(f"floor n={n} {topology}: publisher did not finish in {limit:.0f} s") from exc
            if line is None:
                break
            if line == "T0":
                cpu0 = sum(cpu_seconds(pid) or 0.0 for pid in answerers)
            elif line.startswith("{"):
                cpu1 = sum(cpu_seconds(pid) or 0.0 for pid in answerers)
                result = json.loads(line)
        pub.wait(timeout=30)
        assert pub.stderr is not None
        err = pub.stderr.read()
        dead = [p.pid for p in g.popens[1:] if p.poll() is not None]
        pids = list(g.pids)
    if pub.returncode != 0 or result is None:
        raise RuntimeError(f"floor n={n} {topology}: publisher exited {pub.returncode}: {err.strip()[-500:]}")
    if "error" in result:
        raise RuntimeError(f"floor n={n} {topology}: {result['error']}")
    if cpu0 is not None and cpu1 is not None and result.get("ticks"):
        result["answerer_cpu_ms_per_tick"] = (cpu1 - cpu0) * 1e3 / result["ticks"] / n  # per answerer
    return {"n": n, "topology": topology, "callbacks": callbacks, **result, "answerers_died": len(dead), "pids": pids}


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` (all its threads) from ``/proc/<pid>/stat``."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


if __name__ == "__main__":
    sys.exit(main())
