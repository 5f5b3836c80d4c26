"""``python -m licm_swarm.bench [--only floor,engine] [--quick] [--out bench.json]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from licm_swarm.bench.runner import FULL, QUICK, SECTIONS, Runner, write_json


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m licm_swarm.bench", description=__doc__)
    p.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated sections: {', '.join(SECTIONS)}")
    p.add_argument("--quick", action="store_true", help="small sizes and short runs (under a minute)")
    p.add_argument("--out", type=Path, default=Path("bench.json"), help="JSON results (default bench.json)")
    p.add_argument("--workdir", type=Path, default=None, help="where run directories go (default a temporary directory)")
    p.add_argument("--keep", action="store_true", help="keep the run directories")
    p.add_argument("--wait-idle", type=float, default=0.0, metavar="SECONDS",
                   help="before each measurement wait up to SECONDS for the cores to be under 15%% busy")
    args = p.parse_args(argv)
    sections = tuple(s.strip() for s in args.only.split(",") if s.strip())
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        p.error(f"unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    from licm_swarm.bench import report

    console = report.console()
    runner = Runner(QUICK if args.quick else FULL, sections, args.workdir, args.keep, echo=lambda s: console.print(s, highlight=False),
                    wait_idle=args.wait_idle)

    def on_section(name: str, rows: list[dict]) -> None:
        console.print(report.table(name, rows))
        write_json(args.out, runner.results)  # partial results survive an interrupted run

    try:
        results = runner.run(on_section)
    except KeyboardInterrupt:
        write_json(args.out, runner.results)
        console.print(f"interrupted; partial results in {args.out}")
        return 130
    write_json(args.out, results)
    console.rule("summary")
    report.print_all(results, console)
    console.print(f"results: {args.out}")
    errors = sum(1 for rows in results["sections"].values() for r in rows if r.get("error"))
    return 1 if (errors or results.get("leftover_processes")) else 0


if __name__ == "__main__":
    sys.exit(main())
