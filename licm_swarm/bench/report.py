"""Rich tables of the benchmark's figures."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.table import Table

# per section: (title, [(column header, row key, format)])
COLUMNS: dict[str, tuple[str, list[tuple[str, str, str]]]] = {
    "floor": ("Zenoh floor: 1 publisher, N answering processes, tick barrier", [
        ("N", "n", "d"), ("topology", "topology", "s"), ("callbacks", "callbacks", "s"), ("ticks/s", "ticks_per_s", ",.0f"),
        ("p50 ms", "p50_ms", ".3f"), ("p99 ms", "p99_ms", ".3f"), ("max ms", "max_ms", ".1f"), ("ticks", "ticks", "d"),
        ("timeouts", "timeouts", "d"), ("pub CPU ms/tick", "publisher_cpu_ms_per_tick", ".3f"),
        ("answerer CPU ms/tick", "answerer_cpu_ms_per_tick", ".3f"),
    ]),
    "lockstep": ("Lockstep emulator (licm-swarm up)", [
        ("N", "n", "d"), ("topology", "topology", "s"), ("ticks", "ticks", "d"), ("ticks/s", "ticks_per_s", ",.1f"),
        ("floor ticks/s", "floor_ticks_per_s", ",.0f"), ("lockstep/floor", "ratio_to_floor", ".3f"),
        ("up->1st tick s", "up_to_first_tick_s", ".2f"), ("incidental loss", "incidental_loss", "d"), ("complete", "complete", "s"),
        ("world CPU ms/tick", "world_cpu_ms_per_tick", ".2f"), ("agent CPU ms/tick", "agent_cpu_ms_per_tick", ".2f"),
        ("supervisor CPU ms/tick", "supervisor_cpu_ms_per_tick", ".2f"), ("total CPU ms/tick", "total_cpu_ms_per_tick", ".1f"),
    ]),
    "realtime": ("Realtime clock: the emulator, and the floor's barrier at the same rate (late rounds: barrier > 0.95 period)", [
        ("kind", "kind", "s"), ("N", "n", "d"), ("Hz", "rate_hz", "g"), ("ticks", "ticks", "d"),
        ("real-time factor", "real_time_factor", ".4f"), ("late cmds", "late_cmds", "d"), ("late rounds", "late_rounds", "d"),
        ("overruns", "overruns", "d"), ("incidental loss", "incidental_loss", "d"), ("p99 ms", "p99_ms", ".2f"),
        ("max ms", "max_ms", ".1f"), ("complete", "complete", "s"),
    ]),
    "engine": ("In-process engine, polygon among random obstacles", [
        ("N", "n", "d"), ("obstacles", "obstacles", "d"), ("steps", "steps", "d"), ("steps/s", "steps_per_s", ",.1f"),
        ("agent-steps/s", "agent_steps_per_s", ",.0f"), ("agents near obstacle", "agents_near_obstacle", "d"),
        ("agent-ticks in repulsion", "agent_ticks_in_repulsion", "d"), ("SRM kicks", "srm_triggers", "d"),
    ]),
    "memory": ("Peak RSS (VmHWM) and PSS (MB)", [
        ("N", "n", "d"), ("agent median", "agent_vmhwm_mb_median", ".1f"), ("agent max", "agent_vmhwm_mb_max", ".1f"),
        ("world", "world_vmhwm_mb", ".1f"), ("supervisor", "supervisor_vmhwm_mb", ".1f"), ("bare (all deps)", "bare_vmhwm_mb", ".1f"),
        ("bare (zenoh+numpy)", "bare_zenoh_numpy_vmhwm_mb", ".1f"), ("agent - bare", "agent_over_bare_mb", ".1f"),
        ("agent PSS", "agent_pss_mb_median", ".1f"), ("bare PSS", "bare_pss_mb", ".1f"),
    ]),
    "startup": ("Startup: to the first tick (s), from the supervisor's start of the network / from the command's start", [
        ("N", "n", "d"), ("median", "up_to_first_tick_s_median", ".2f"), ("runs", "up_to_first_tick_s", "list"),
        ("command median", "command_to_first_tick_s_median", ".2f"), ("command runs", "command_to_first_tick_s", "list"),
    ]),
    "command": ("The quick start's command, licm-swarm up --shape triangle, end to end (s, medians), and its figures alone", [
        ("runs", "runs", "len"), ("wall", "wall_s_median", ".2f"), ("command->1st tick", "command_to_first_tick_s_median", ".2f"),
        ("ticks", "ticks_wall_s_median", ".2f"), ("figures after metrics", "figures_after_metrics_s_median", ".2f"),
        ("last line->exit", "last_line_to_exit_s_median", ".3f"), ("figures one by one", "figures_serial_s_median", ".2f"),
        ("figures, scenes in a child", "figures_parallel_s_median", ".2f"),
    ]),
    "scale": ("Scale: many agents, up -> first tick, tick rate, memory (PSS: shared pages counted once; MB)", [
        ("N", "n", "d"), ("topology", "topology", "s"), ("ticks", "ticks", "d"), ("ticks/s", "ticks_per_s", ",.1f"),
        ("up->1st tick s", "up_to_first_tick_s", ".2f"), ("command->1st tick s", "command_to_first_tick_s", ".2f"),
        ("incidental loss", "incidental_loss", "d"), ("start->target", "start_distance", ".1f"),
        ("final->target", "final_target_distance", ".1f"),
        ("PSS sum", "pss_total_mb", ",.0f"), ("RSS sum", "rss_total_mb", ",.0f"), ("largest RSS", "largest_rss_mb", ".0f"),
        ("agent PSS", "agent_pss_mb_median", ".1f"), ("bare PSS", "bare_pss_mb", ".1f"), ("agent/bare", "agent_over_bare", ".2f"),
        ("complete", "complete", "s"),
    ]),
    "liveness": ("Failure detection: SIGKILL -> liveliness DELETE", [
        ("kills", "kills", "d"), ("median ms", "median_ms", ".2f"), ("max ms", "max_ms", ".2f"), ("min ms", "min_ms", ".2f"),
        ("missed", "missed", "d"),
    ]),
}


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    if spec == "len":
        return str(len(value))
    if spec == "list":
        return ", ".join("-" if v is None else f"{v:.2f}" for v in value)
    if spec == "s" or isinstance(value, bool):
        return str(value)
    try:
        return format(value, spec)
    except (TypeError, ValueError):
        return str(value)


def table(section: str, rows: list[dict]) -> Table:
    title, cols = COLUMNS[section]
    t = Table(title=title, title_justify="left")
    for header, _, spec in cols:
        t.add_column(header, justify="left" if spec == "s" else "right")
    t.add_column("note")
    for i, row in enumerate(rows):
        note = f"error [{i + 1}]" if row.get("error") else ""
        if row.get("foreign_cpu_frac", 0) >= 0.1:
            note += f" others used {row['foreign_cpu_frac']:.0%} CPU"
        if row.get("steal_frac", 0) >= 0.05:
            note += f" steal {row['steal_frac']:.0%}"
        if row.get("leftover_processes"):
            note += f" leftover pids {row['leftover_processes']}"
        t.add_row(*[_fmt(row.get(key), spec) for _, key, spec in cols], note.strip())
    errors = [f"[{i + 1}] {row['error']}" for i, row in enumerate(rows) if row.get("error")]
    if errors:
        t.caption = "\n".join(errors)
        t.caption_justify = "left"
    return t


def console() -> Console:
    """A console wide enough for the tables also when the output is a file or a pipe."""
    c = Console()
    return c if c.is_terminal else Console(width=200)


def print_all(results: dict, console: Console | None = None) -> None:
    console = console or globals()["console"]()
    m = results["machine"]
    console.print(f"[bold]licm-swarm bench[/] {results['date']}  nproc={m['nproc']}  python={m['python']}  zenoh={m['zenoh']}  "
                  f"load={m['loadavg_at_start'][0]:.2f}->{m.get('loadavg_at_end', [float('nan')])[0]:.2f}")
    for name, rows in results["sections"].items():
        console.print(table(name, rows))
    if results.get("leftover_processes"):
        console.print(f"[red]processes still alive: {results['leftover_processes']}[/]")
