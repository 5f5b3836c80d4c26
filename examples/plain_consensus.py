"""Leader-follower consensus without any potential field: the baseline LICM's APF and SRM improve on.

The paper's eq. (13) and (16) with the repulsion and the stress response taken out:

- leader:   ``u_N = sat(gamma (q_t - q_N) + kappa c_N)``
- follower: ``u_i = sat(epsilon c_i)``

with ``c_i = sum_j ((q_j - q_i) - (d_j - d_i))`` over the consensus neighbours heard (eq. 12)
and ``sat`` the saturation to ``v_max``.  Nothing steers around an obstacle, so on the paper's
obstacle field the formation runs into them (``collisions`` > 0, ``min_obstacle_clearance``
near 0) - what the metrics must show (tests/unit/test_laws.py).
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field

from licm_swarm.agent.laws import AgentView, Command
from licm_swarm.agent.laws import Law as BaseLaw


class ConsensusParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    leader_waits: bool = Field(True, description="The leader adds kappa c_N (eq. 13); false: it heads for the target alone.")


class Law(BaseLaw):
    summary = "plain leader-follower consensus (eq. 12, 13, 16) without APF or SRM: the baseline that runs into obstacles"
    Params = ConsensusParams
    params: ConsensusParams  # the validated [control.params] (typed for the checker)

    def command(self, view: AgentView, state: None) -> Command:
        g = self.gains
        cx = cy = 0.0
        for x, y, dx, dy in view.nbr:
            cx += (x - view.q[0]) - dx
            cy += (y - view.q[1]) - dy
        if view.is_leader:
            k = g.kappa if self.params.leader_waits else 0.0
            ux = g.gamma * (view.target[0] - view.q[0]) + k * cx
            uy = g.gamma * (view.target[1] - view.q[1]) + k * cy
        else:
            ux, uy = g.epsilon * cx, g.epsilon * cy
        speed = math.hypot(ux, uy)
        if speed > g.v_max:
            ux, uy = ux * (g.v_max / speed), uy * (g.v_max / speed)
        return Command((ux, uy), None)
