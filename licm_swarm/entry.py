"""The ``licm-swarm`` command's entry point: for ``up``, the launcher starts first.

The command's own imports (the CLI, the configuration models, the supervisor) take as long as the
launcher's (the role modules); started before them, the launcher imports on the other core
meanwhile, and the run's first fork does not wait for it.  Only the standard library and the
launcher module are imported before the decision; everything else is the CLI's (``licm_swarm.cli``),
whose imports a Ctrl-C may interrupt: that is one line and exit 130 too.
"""

from __future__ import annotations

import gc
import sys


def starts_a_run(argv: list[str]) -> bool:
    """Whether ``licm-swarm ARGV`` launches a run's processes (``up``, not its help)."""
    return bool(argv) and argv[0] == "up" and not {"--help", "-h"} & set(argv[1:])


def main() -> None:
    from licm_swarm import launcher

    try:
        if starts_a_run(sys.argv[1:]):
            launcher.prestart()
        from licm_swarm.cli import main as cli_main

        cli_main()
    except KeyboardInterrupt:  # Ctrl-C during the imports, before the CLI handles it: one line, as there
        print("licm-swarm: interrupted", file=sys.stderr)
        sys.exit(130)
    finally:
        launcher.discard_prestarted()  # one not taken: the command ended before its run
        # the interpreter's exit collects every object still alive (matplotlib's, numpy's, the
        # run's): 0.25-0.4 s after a run that drew its figures. Frozen, they are not scanned; files
        # are closed by then, and the standard streams and atexit handlers are flushed and run as usual
        gc.freeze()


if __name__ == "__main__":
    main()
