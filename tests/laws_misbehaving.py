"""A law that misbehaves on purpose, at one agent from one tick on (tests of agent/laws.py's guard).

``[control.params] how = "raise" | "nan" | "inf" | "shape" | "type" | "slow"`` (or ``"init"``,
``"state"``: its constructor, or agent ``agent``'s initial state, raises); e2e tests copy this
file next to the run, where every process of the run imports it as ``laws_misbehaving:Law``.
"""

from __future__ import annotations

import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from licm_swarm.agent.laws import AgentView, Command
from licm_swarm.agent.laws import Law as BaseLaw


class Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    how: Literal["raise", "nan", "inf", "shape", "type", "slow", "init", "state"] = "raise"
    agent: int = 2
    at_tick: int = 5
    slow_s: float = 1.0


class Law(BaseLaw):
    summary = "misbehaves on purpose (tests)"
    Params = Params

    def __init__(self, params: Any, gains: Any) -> None:
        super().__init__(params, gains)
        if params.how == "init":
            raise RuntimeError("no licence for the solver")

    def initial_state(self, agent: int) -> Any:
        p: Any = self.params
        if p.how == "state" and agent == p.agent:
            raise KeyError(agent)
        return None

    def command(self, view: AgentView, state: Any) -> Any:
        p: Any = self.params
        if view.agent != p.agent or view.tick < p.at_tick:
            return Command((0.01, 0.0), state)
        if p.how == "raise":
            raise ZeroDivisionError("division by zero in the author's code")
        if p.how == "nan":
            return Command((float("nan"), 0.0), state)
        if p.how == "inf":
            return ((0.0, float("inf")), state)
        if p.how == "shape":
            return Command((0.1, 0.2, 0.3), state)  # type: ignore[arg-type]
        if p.how == "type":
            return "fast"
        time.sleep(p.slow_s)
        return Command((0.0, 0.0), state)
