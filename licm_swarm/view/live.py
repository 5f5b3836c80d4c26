"""The live view of ``up --view`` and ``sim --view``: ticks handed over by the run's loop, logged
to Rerun from a background thread.

The run's loop only calls :meth:`LiveView.submit_telemetry` / :meth:`LiveView.submit_record`,
which put immutable data (the telemetry's bytes, or copies of the engine's arrays) on a queue; it
never waits for the viewer and nothing flows back, so what the run computes is the same with and
without ``--view``.  The thread drains the queue in batches (one ``send_columns`` per entity per
batch), so it keeps up at 100 agents.

Modes: ``auto`` (native window with a display, else web), ``native``, ``web`` (the web viewer on
127.0.0.1, its URL printed), ``rrd`` (no viewer: the recording only, ``run.rrd`` in the run
directory).  Every mode also saves ``run.rrd``.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from licm_swarm.config import Scenario
from licm_swarm.view import ViewUnavailable, require
from licm_swarm.view.frames import LinkTicks, RunStatic, SwarmTicks, ideal_links, scheduled_faults

MODES = ("auto", "native", "web", "rrd")
BATCH_MAX = 256
BATCH_SECONDS = 0.1  # what the live view sends lags the run by about this much (what a viewer shows: docs/live-view.md)
_STOP = object()


def check_mode(mode: str) -> str | None:
    """Why ``--view MODE`` cannot work here (None: it can)."""
    if mode not in MODES:
        return f"--view {mode}: use auto, native, web or rrd"
    try:
        require("rerun", what="--view")
    except ViewUnavailable as exc:
        return str(exc)
    return None


class LiveView:
    def __init__(self, scenario: Scenario, mode: str, echo: Callable[[str], None] = print) -> None:
        self.scenario, self.mode, self.echo = scenario, mode, echo
        self.static = RunStatic.of(scenario, scheduled_faults(scenario))
        self.n = self.static.n
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._rec: Any = None
        self._frozen = np.zeros(self.n, dtype=bool)
        self.error: BaseException | None = None
        self.ticks_logged = 0

    # -- the run's side (cheap, never blocks) --------------------------------------------------------
    def submit_telemetry(self, tel: Any) -> None:
        """An ``up`` tick: the decoded telemetry (its fields are bytes, never changed afterwards)."""
        if self._thread is not None:
            self._queue.put(("tel", tel))

    def submit_record(self, rec: Any) -> None:
        """A ``sim`` tick: an engine TickRecord, copied (the engine may reuse its arrays)."""
        if self._thread is None:
            return
        self._queue.put(("rec", (int(rec.tick), np.array(rec.q, dtype=float), np.array(rec.alive, dtype=bool),
                                 np.array(rec.srm_active, dtype=bool), int(rec.leader))))

    def event(self, kind: str, tick: int, fields: dict[str, Any]) -> None:
        """A supervisor event (freeze / resume: the frozen state of an agent)."""
        if self._thread is not None:
            self._queue.put(("event", (kind, tick, dict(fields))))

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self, run_dir: Path) -> None:
        """Open the recording (and the viewer); if the viewer cannot start, say so in one line and
        run without it (the run itself never depends on the view)."""
        try:
            self._start(run_dir)
        except Exception as exc:  # ViewerError, or the recording's file: the run must not depend on its view
            self.echo(f"licm-swarm: --view: {exc}; the run goes on without the live view")
            self.close(hold=False)

    def _start(self, run_dir: Path) -> None:
        import rerun as rr

        from licm_swarm.view.rerun_log import blueprint, new_recording

        mode = self.mode
        if mode == "auto":
            from licm_swarm.view.commands import has_display

            mode = "native" if has_display() else "web"
            if mode == "web":
                self.echo("licm-swarm: --view: no display here, serving the web viewer instead")
        run_dir.mkdir(parents=True, exist_ok=True)
        self.rrd_path = run_dir / "run.rrd"
        rec = new_recording(self.static, recording_id=f"live-{run_dir.name}")
        sinks: list[Any] = [rr.FileSink(str(self.rrd_path))]
        if mode in ("native", "web"):
            from licm_swarm.view.server import ViewerServer

            # its log in the run's logs/: a supervisor killed mid-run leaves nothing in the temp dir
            self._server = ViewerServer(web=mode == "web", log_dir=run_dir / "logs").__enter__()
            sinks.append(rr.GrpcSink(self._server.grpc_url))
            self.echo(f"licm-swarm: live view: {self._server.url}" if mode == "web" else "licm-swarm: live view: native viewer started")
        rec.set_sinks(*sinks, default_blueprint=blueprint(self.static))
        self._rec = rec
        self.resolved_mode = mode
        self._thread = threading.Thread(target=self._run, name="licm-view", daemon=True)
        self._thread.start()

    def drain(self) -> None:
        """Log what is queued and flush run.rrd (the run's loop is over)."""
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None
        if self._rec is not None:
            self._rec.flush()

    def close(self, hold: bool | None = None) -> None:
        """:meth:`drain`, then (``hold``: default when stdout is a terminal) keep the viewer up
        until Ctrl-C; then stop it."""
        try:
            self.drain()
            if hold is None:
                hold = sys.stdout.isatty()
            if self._server is not None and hold:
                self.echo("licm-swarm: the run is over; the viewer stays up until Ctrl-C")
                self._server.wait()
        finally:
            if self._rec is not None:
                self._rec.disconnect()
                self._rec = None
            if self._server is not None:
                self._server.close()
                self._server = None

    # -- the thread -----------------------------------------------------------------------------------
    def _run(self) -> None:
        from licm_swarm.view.rerun_log import RerunLogger

        try:
            logger = RerunLogger(self._rec, self.static)
            stop = False
            while not stop:
                items = [self._queue.get()]
                # gather ticks for a moment: a batch costs about as much as a tick, so batches of one
                # tick would take the interpreter from the run's loop on every tick
                time.sleep(BATCH_SECONDS)
                while len(items) < BATCH_MAX:
                    try:
                        items.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                if items[-1] is _STOP or _STOP in items:
                    stop = True
                    items = [i for i in items if i is not _STOP]
                batch = self._batch(items)
                if batch is not None:
                    logger.log(batch)
                    self.ticks_logged += len(batch)
        except BaseException as exc:  # the view must never take the run down: say it once, drop the rest
            self.error = exc
            self.echo(f"licm-swarm: live view stopped: {exc}")
            while True:
                try:
                    if self._queue.get(timeout=0.5) is _STOP:
                        break
                except queue.Empty:
                    continue

    def _batch(self, items: list[Any]) -> SwarmTicks | None:
        rows: list[tuple[Any, ...]] = []
        for kind, payload in items:
            if kind == "event":
                name, _tick, fields = payload
                agent = fields.get("agent")
                if isinstance(agent, int) and 1 <= agent <= self.n and name in ("freeze", "resume"):
                    self._frozen[agent - 1] = name == "freeze"
                continue
            rows.append((kind, payload, self._frozen.copy()))
        if not rows:
            return None
        n = self.n
        tick, q, alive, srm, leader, late = [], [], [], [], [], []
        grids: dict[str, list[np.ndarray]] = {k: [] for k in ("in_range", "delivered", "age", "sent", "dropped", "late")}
        frozen = np.stack([r[2] for r in rows])
        tel_rows = rows[0][0] == "tel"
        for kind, payload, _ in rows:
            if kind == "tel":
                rec = payload.record
                tick.append(rec.tick)
                q.append(rec.q)
                alive.append(rec.alive)
                srm.append(rec.srm_active)
                leader.append(rec.leader)
                late.append(len(payload.late))
                grids["in_range"].append(payload.in_range)
                grids["delivered"].append(payload.delivered)
                grids["age"].append(payload.age)
                grids["sent"].append(payload.sent)
                grids["dropped"].append(payload.dropped)
                grids["late"].append(payload.late_delivered)
            else:
                k, qq, al, sr, ld = payload
                tick.append(k)
                q.append(qq)
                alive.append(al)
                srm.append(sr)
                leader.append(ld)
                late.append(0)
        qa, aa = np.stack(q), np.stack(alive)
        if tel_rows:
            links = LinkTicks(np.stack(grids["in_range"]), np.stack(grids["delivered"]), np.stack(grids["age"]),
                              np.stack(grids["sent"]), np.stack(grids["dropped"]), np.stack(grids["late"]))
        else:
            links = ideal_links(qa, aa, self.scenario.limits.rho_com)
        return SwarmTicks(np.array(tick, dtype=np.int64), qa.reshape(-1, n, 2), aa, np.stack(srm), np.array(leader, dtype=np.int64),
                          frozen, np.array(late, dtype=np.int64), links)
