"""Watch a run live, replay it, export it: the Rerun view, the MCAP export and the animation.

The Rerun and MCAP parts need the optional extra (``pip install 'licm-swarm[view]'``); the
animation needs only matplotlib.  :func:`require` says in one line what is missing.
"""

from __future__ import annotations

import importlib

INSTALL_HINT = "pip install 'licm-swarm[view]'"


class ViewUnavailable(Exception):
    """An optional package the command needs is not installed (one line for the user)."""


def require(*modules: str, what: str) -> None:
    """Raise :class:`ViewUnavailable` unless every module can be imported."""
    missing = []
    for m in modules:
        try:
            importlib.import_module(m)
        except ImportError:
            missing.append(m)
    if missing:
        raise ViewUnavailable(f"{what} needs {', '.join(missing)}, an optional extra: {INSTALL_HINT}")
