"""``python -m licm_swarm ...`` is the ``licm-swarm`` command."""

from licm_swarm.entry import main

if __name__ == "__main__":
    main()
