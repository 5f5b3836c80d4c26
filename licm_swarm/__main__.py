"""``python -m licm_swarm ...`` is the ``licm-swarm`` command."""

from licm_swarm.entry import main

main()
