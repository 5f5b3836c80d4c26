"""Every role checks that its peers run the same scenario.

Roles started by hand (``licm-swarm world | agent | supervise``, containers) each load their own
scenario; a world started with ``--shape triangle`` and agents with ``--shape square`` would
otherwise run to ``k_max`` and call it a run.  Each role answers queries on
``licm/<run>/scenario/<role>`` with its scenario's *seal* (a digest of the resolved scenario,
without the ``[zenoh]`` section, which legitimately differs from role to role) and checks the seals
of the roles it depends on before the first tick; a mismatch is refused with one line naming both.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from licm_swarm.config import Scenario, scenario_to_dict

# a role that refuses stays this long (token and seal up) before it exits, so that the roles it
# refused can see it and say so too, instead of waiting for a peer that vanished
LINGER_S = 2.0

if TYPE_CHECKING:  # the sessions' types only: the seal itself is plain hashing
    import zenoh


@dataclass(frozen=True)
class ScenarioSeal:
    """What a role says about its scenario: its role name, the scenario's name and digest."""

    role: str
    name: str
    digest: str

    @classmethod
    def of(cls, scenario: Scenario, role: str) -> ScenarioSeal:
        data = scenario_to_dict(scenario)
        data.pop("zenoh", None)
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return cls(role, scenario.name, hashlib.sha256(text.encode()).hexdigest()[:16])

    def payload(self) -> bytes:
        return json.dumps({"role": self.role, "name": self.name, "digest": self.digest}).encode()

    @classmethod
    def parse(cls, payload: bytes) -> ScenarioSeal | None:
        """A peer's seal, or None for anything malformed (a hostile reply changes nothing)."""
        try:
            data: Any = json.loads(payload.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            return None
        if not isinstance(data, dict) or not all(isinstance(data.get(k), str) for k in ("role", "name", "digest")):
            return None
        if len(data["role"]) > 64 or len(data["name"]) > 200 or len(data["digest"]) > 64:
            return None
        return cls(data["role"], data["name"], data["digest"])

    def mismatch(self, other: ScenarioSeal) -> str | None:
        """One line naming both when ``other`` runs another scenario, else None."""
        if other.digest == self.digest:
            return None
        return (f"{other.role} runs scenario {other.name!r} (seal {other.digest}) but this {self.role} runs "
                f"{self.name!r} (seal {self.digest}): start every role with the same --shape/--config/--set")


def key(prefix: str, role: str) -> str:
    """Where ``role`` (``world``, ``supervisor``, ``agent-3``) answers with its seal."""
    return f"{prefix}/scenario/{role}"


def declare(session: zenoh.Session, prefix: str, seal: ScenarioSeal) -> zenoh.Queryable:
    """Answer seal queries for this role for as long as the returned queryable lives."""
    payload = seal.payload()

    def answer(query: zenoh.Query) -> None:
        query.reply(key(prefix, seal.role), payload)

    return session.declare_queryable(key(prefix, seal.role), answer)


# up to this many roles are asked one key each; more are asked with one wildcard query (every role answers it)
ASK_EACH_UP_TO = 16


def check(session: zenoh.Session, prefix: str, mine: ScenarioSeal, roles: list[str], timeout: float = 5.0) -> list[str]:
    """Ask ``roles`` for their seals: one line per role that runs another scenario or did not answer
    within ``timeout``.  A role whose token is up may not have its queryable known to the network
    yet (the declarations travel on their own): roles that did not answer are asked again until
    the timeout.  A few roles are asked on their own keys (the world checks agents as they come up:
    a wildcard query each time would make every agent already up answer again, N^2 / 2 replies
    over a start-up); many at once (``supervise``) with one wildcard query."""
    problems: dict[str, str] = {}
    pending = set(roles)
    deadline = time.monotonic() + timeout
    while pending:
        left = max(0.05, deadline - time.monotonic())
        if len(pending) == 1 or len(pending) > ASK_EACH_UP_TO:
            targets = [key(prefix, next(iter(pending))) if len(pending) == 1 else key(prefix, "*")]
        else:
            targets = [key(prefix, role) for role in sorted(pending)]
        queries = [session.get(target, timeout=left) for target in targets]  # all in flight at once
        for replies in queries:
            for reply in replies:
                ok = getattr(reply, "ok", None)
                if ok is None:
                    continue
                seal = ScenarioSeal.parse(ok.payload.to_bytes())
                # a reply must come from the key of the role it names (no one answers for another role)
                if seal is None or seal.role not in pending or str(ok.key_expr) != key(prefix, seal.role):
                    continue
                pending.discard(seal.role)
                line = mine.mismatch(seal)
                if line:
                    problems[seal.role] = line
        if not pending or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    for role in pending:
        problems[role] = f"{role} did not say which scenario it runs (no answer on {key(prefix, role)} within {timeout:g} s)"
    return [problems[r] for r in roles if r in problems]
