"""``python -m licm_swarm.bench``: one benchmark run of the emulator and what bounds it.

Sections (each selectable with ``--only``):

- ``floor``     Zenoh floor: one publisher process, N answering processes, a tick barrier;
- ``lockstep``  the lockstep emulator's ticks/s (``licm-swarm up``) and its ratio to the floor;
- ``realtime``  the realtime clock: real-time factor and late commands (and the floor at the same rate);
- ``engine``    the in-process engine's steps/s among random obstacles;
- ``memory``    peak RSS of an agent process against a bare Zenoh process;
- ``startup``   ``up`` to the first tick, median of 3;
- ``liveness``  SIGKILL -> liveliness token gone, as seen by another session.

Two diagnostics go with it: ``python -m licm_swarm.bench.profile`` (CPU per tick of every process
of a lockstep run, split by thread, optionally py-spy stacks) and ``python -m
licm_swarm.bench.hotspots`` (the cost of each piece of the tick's data path, in one process,
without Zenoh).

Every child is a real OS process started with :mod:`subprocess` in its own process group and
killed in a ``finally`` (:mod:`licm_swarm.bench.procs`).  This package imports nothing heavy at
import time: the answering processes of the floor import only Zenoh.
"""
