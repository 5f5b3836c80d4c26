"""The ``licm-swarm`` command's entry point: for ``up``, the launcher starts first.

The command's own imports (the CLI, the configuration models, the supervisor) take as long as the
launcher's (the role modules); started before them, the launcher imports on the other core
meanwhile, and the run's first fork does not wait for it.  Only the standard library and the
launcher module are imported before the decision; everything else is the CLI's (``licm_swarm.cli``).
"""

from __future__ import annotations

import sys


def starts_a_run(argv: list[str]) -> bool:
    """Whether ``licm-swarm ARGV`` launches a run's processes (``up``, not its help)."""
    return bool(argv) and argv[0] == "up" and not {"--help", "-h"} & set(argv[1:])


def main() -> None:
    prestarted = starts_a_run(sys.argv[1:])
    if prestarted:
        from licm_swarm import launcher

        launcher.prestart()
    try:
        from licm_swarm.cli import main as cli_main

        cli_main()
    finally:
        if prestarted:
            launcher.discard_prestarted()  # not taken: the command ended before its run


if __name__ == "__main__":
    main()
