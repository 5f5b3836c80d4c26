"""A bare process for the memory baseline: imports the emulator's dependencies, opens one session, idles.

``python -m licm_swarm.bench.bare --mode peer --connect EP --listen tcp/127.0.0.1:0``

It imports numpy, scipy (the package only: its submodules load lazily), msgpack, pydantic and
zenoh (or only the modules given with ``--imports``), opens a Zenoh session with the given endpoints (the agents' own helper,
:func:`licm_swarm.zsession.open_session`), declares nothing, and sleeps until SIGTERM.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time

DEPENDENCIES = ("numpy", "scipy", "msgpack", "pydantic", "zenoh")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench.bare")
    p.add_argument("--mode", default="peer")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--imports", default=",".join(DEPENDENCIES), help="comma-separated modules to import first")
    args = p.parse_args(argv)
    for module in filter(None, args.imports.split(",")):
        importlib.import_module(module)
    from licm_swarm.proc import become_supervised_child
    from licm_swarm.zsession import Endpoints, open_session

    become_supervised_child()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    with open_session(Endpoints(args.mode, tuple(args.connect), tuple(args.listen))):
        print("ready", flush=True)
        while True:
            time.sleep(3600)


if __name__ == "__main__":
    sys.exit(main())
