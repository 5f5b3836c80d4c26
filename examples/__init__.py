"""Control laws written against the plugin interface (docs/laws.md), as a user would write them.

``control.law = "examples.plain_consensus:Law"`` or ``"examples.distance_formation:Law"``; this
project's own pyproject.toml also registers them under the entry-point group ``licm_swarm.laws``
(``plain-consensus``, ``distance-formation``), as any installed package can.
"""
