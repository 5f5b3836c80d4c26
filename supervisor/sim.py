"""``licm-swarm sim``: run a scenario in the in-process engine and write its run directory."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from licm_swarm import engine
from licm_swarm.agent.laws import LawFailure
from licm_swarm.config import Scenario
from licm_swarm.outcome import Interruption, exit_code, summary_line
from licm_swarm.supervisor.figures import verdict
from licm_swarm.supervisor.results import RunWriter, default_run_dir


def run_sim(scenario: Scenario, out: Path | None, plots: bool = True, echo=print, view: Any = None) -> int:
    """Run to arrival or k_max; exit code 0 when it arrived, 1 when it did not or the law failed
    (an ``error`` event naming the agent and the law, the run ends aborted; Ctrl-C gives 130).

    ``view``: a :class:`licm_swarm.view.live.LiveView` (``--view``) that gets a copy of every tick."""
    run_dir = Path(out) if out is not None else default_run_dir(scenario.name)
    writer = RunWriter(run_dir, scenario, mode="sim")
    writer.event("start", 0, n=scenario.n, engine="in-process")
    on_tick: Callable[[engine.TickRecord], None] = writer.record
    if view is not None:  # --view hook: the viewer's thread logs a copy of each tick; the engine never waits for it
        view.start(run_dir)

        def on_tick(rec: engine.TickRecord) -> None:
            writer.record(rec)
            view.submit_record(rec)
    try:
        try:
            result = engine.run(scenario, on_tick=on_tick)
        finally:
            if view is not None:
                view.drain()  # the rest of the queue logged, run.rrd saved (the CLI stops the viewer)
    except KeyboardInterrupt:
        metrics = writer.close(complete=False, reason="interrupted")
        echo(f"interrupted at tick {metrics['ticks']}; partial run in {run_dir}")
        Interruption.said = True
        return 130
    except LawFailure as failure:  # the ticks before it are recorded: the partial run stays readable
        writer.event("error", failure.tick, agent=failure.agent, law=failure.law, reason=str(failure))
        metrics = writer.close(complete=False, reason=f"aborted: {failure}")
        echo(f"licm-swarm: error: {failure}; partial run in {run_dir}")
        return 1
    metrics = writer.close(complete=True, reason=result.reason)
    if plots:
        from licm_swarm.supervisor import plots as plotting

        plotting.write_all(run_dir)
    echo(summary_line(metrics))
    if not metrics["arrived"]:
        echo(f"not arrived: {verdict(metrics)}")
    echo(f"run directory: {run_dir}")
    return exit_code(metrics)
