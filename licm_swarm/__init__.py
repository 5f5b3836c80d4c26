"""licm-swarm: LICM formation control emulated with one OS process per agent over Eclipse Zenoh."""

__version__ = "0.1.0"
