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

import zenoh

from licm_swarm.config import Scenario, scenario_to_dict

# a role that refuses stays this long (token and seal up) before it exits, so that the roles it
# refused can see it and say so too, instead of waiting for a peer that vanished
LINGER_S = 2.0

if TYPE_CHECKING:
    from licm_swarm.auth import Auth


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


def declare(session: zenoh.Session, prefix: str, seal: ScenarioSeal, auth: Auth) -> zenoh.Queryable:
    """Answer seal queries for this role for as long as the returned queryable lives; every answer
    carries the run key's tag (an answer from outside the run does not verify)."""
    payload = seal.payload()
    where = key(prefix, seal.role)
    tag = auth.tag(where, payload)

    def answer(query: zenoh.Query) -> None:
        query.reply(where, payload, attachment=tag)

    return session.declare_queryable(key(prefix, seal.role), answer)


# up to this many roles are asked one key each; more are asked with one wildcard query (every role answers it)
ASK_EACH_UP_TO = 16


def check(session: zenoh.Session, prefix: str, mine: ScenarioSeal, roles: list[str], auth: Auth, timeout: float = 5.0,
          attacks: list[str] | None = None) -> list[str]:
    """Ask ``roles`` for their seals: one line per role that runs another scenario or did not answer
    within ``timeout``.  Every queryable that matches is asked (``QueryTarget.ALL``, no
    consolidation), so a second answerer cannot hide the role's own answer: an answer without the
    run key's tag, or a second authenticated answer for one role, is an attack - appended to
    ``attacks`` (one line each), never a mismatch blamed on the role.  A role whose token is up
    may not have its queryable known to the network yet (the declarations travel on their own):
    roles that did not answer are asked again until the timeout.  A few roles are asked on their
    own keys (the world checks agents as they come up: a wildcard query each time would make every
    agent already up answer again, N^2 / 2 replies over a start-up); many at once
    (``supervise``) with one wildcard query."""
    problems: dict[str, str] = {}
    pending = set(roles)
    deadline = time.monotonic() + timeout
    while pending:
        left = max(0.05, deadline - time.monotonic())
        if len(pending) == 1 or len(pending) > ASK_EACH_UP_TO:
            targets = [key(prefix, next(iter(pending))) if len(pending) == 1 else key(prefix, "*")]
        else:
            targets = [key(prefix, role) for role in sorted(pending)]
        queries = [session.get(target, timeout=left, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
                   for target in targets]  # all in flight at once
        for replies in queries:
            answered: dict[str, list[ScenarioSeal]] = {}
            for reply in replies:
                ok = getattr(reply, "ok", None)
                if ok is None:
                    continue
                if not auth.sample_ok(ok):
                    if attacks is not None and len(attacks) < 100:
                        attacks.append(f"an answer on {str(ok.key_expr)[:200]} without the run key's tag (not from a role of the run)")
                    continue
                seal = ScenarioSeal.parse(ok.payload.to_bytes())
                # a reply must come from the key of the role it names (no one answers for another role)
                if seal is None or seal.role not in pending or str(ok.key_expr) != key(prefix, seal.role):
                    continue
                answered.setdefault(seal.role, []).append(seal)
            for role, seals in answered.items():
                if len(seals) > 1 and attacks is not None:
                    attacks.append(f"{len(seals)} authenticated answers for {role} (a second process holds the run key)")
                pending.discard(role)
                lines = [mine.mismatch(s) for s in seals]
                if all(lines):  # judged by the role's own answer when one of them agrees
                    problems[role] = lines[0]  # type: ignore[assignment]  # all() said it is a str
        if not pending or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    for role in pending:
        problems[role] = f"{role} did not say which scenario it runs (no answer on {key(prefix, role)} within {timeout:g} s)"
    return [problems[r] for r in roles if r in problems]
