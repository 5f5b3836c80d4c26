"""Distance-based formation control: each follower keeps the distances to its neighbours, not their
relative positions.

The gradient law of Krick, Broucke and Francis, "Stabilisation of infinitesimally rigid formations
of multi-robot networks", Int. J. Control 82(3), 2009 (also eq. (13) of Oh, Park and Ahn, "A survey
of multi-agent formation control", Automatica 53, 2015):

    ``u_i = -k sum_j (|q_i - q_j|^2 - d_ij^2) (q_i - q_j)``,   ``d_ij = |d_i - d_j|``

the gradient of the potential ``(k / 4) sum (|q_i - q_j|^2 - d_ij^2)^2``, for the followers.  The
leader heads for the target at most at ``leader_speed`` and, unless ``leader_yields``, does not
take the gradient term: the followers' lag would hold it back (each stretched edge pulls it as
hard as its goal does).  With ``avoid`` every agent adds the APF repulsion of eq. (7) from its
sensed obstacles and neighbours (Khatib, 1986), weighted by ``gains.mu``.

The law needs no common frame: the shape it holds is the formation's up to rotation (and, on a
graph that is not rigid, such as the square's or the hexagon's ring, up to flexing), so the
offset-based ``formation_error`` measures more than the law controls.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field

from licm_swarm.agent.laws import AgentView, Command
from licm_swarm.agent.laws import Law as BaseLaw


class DistanceParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    gain: float = Field(0.02, gt=0, le=10, description="k of the gradient law.")
    leader_speed: float = Field(0.05, gt=0, le=100, description="Bound on the leader's pull toward the target.")
    avoid: bool = Field(True, description="Add the APF repulsion of eq. (7) from sensed obstacles and other agents.")
    leader_yields: bool = Field(False, description="The leader takes the gradient term too (it then waits for its followers).")


def _repulsion(qx: float, qy: float, sources: list[tuple[float, float]], reach: float, k_r: float) -> tuple[float, float]:
    fx = fy = 0.0
    for sx, sy in sources:
        ax, ay = qx - sx, qy - sy
        rho = math.hypot(ax, ay)
        if 0.0 < rho <= reach:
            f = k_r * (1.0 / rho - 1.0 / reach) / (rho * rho * rho)
            fx, fy = fx + ax * f, fy + ay * f
    return fx, fy


def _sat(x: float, y: float, bound: float) -> tuple[float, float]:
    r = math.hypot(x, y)
    return (x * bound / r, y * bound / r) if r > bound else (x, y)


class Law(BaseLaw):
    summary = "distance-based gradient formation law (Krick, Broucke & Francis 2009) with a bounded leader pull and APF repulsion"
    Params = DistanceParams
    params: DistanceParams  # the validated [control.params] (typed for the checker)

    def command(self, view: AgentView, state: None) -> Command:
        g, p = self.gains, self.params
        qx, qy = view.q
        ux = uy = 0.0
        for x, y, dx, dy in view.nbr if not view.is_leader or p.leader_yields else ():
            # (dx, dy) = d_j - d_i: its length is the distance the formation asks for
            ex, ey = qx - x, qy - y
            err = (ex * ex + ey * ey) - (dx * dx + dy * dy)
            ux -= p.gain * err * ex
            uy -= p.gain * err * ey
        if view.is_leader:
            px, py = _sat(g.gamma * (view.target[0] - qx), g.gamma * (view.target[1] - qy), p.leader_speed)
            ux, uy = ux + px, uy + py
        if p.avoid:
            fx, fy = _repulsion(qx, qy, view.obstacles, g.rho_m, g.k_r)
            ax, ay = _repulsion(qx, qy, view.agents, g.rho_a, g.k_r)
            ux, uy = ux + g.mu * (fx + ax), uy + g.mu * (fy + ay)
        return Command(_sat(ux, uy, g.v_max), None)
