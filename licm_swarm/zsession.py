"""Zenoh session set-up: one helper builds every process's ``zenoh.Config``.

Settings come from the scenario's ``[zenoh]`` section, then environment variables
(``LICM_ZENOH_MODE``, ``LICM_ZENOH_CONNECT``, ``LICM_ZENOH_LISTEN``: comma-separated endpoints),
then command-line flags, the last one given winning.  Multicast scouting is off unless asked for:
processes find each other through explicit endpoints (and gossip among peers).  A secure run
(``Endpoints.secure``, the roles' ``--secure DIR``) adds TLS with client certificates, user/password
and, on the router, the access rules (``licm_swarm/secure.py``), the same way for every role.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import socket
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import zenoh

if TYPE_CHECKING:
    from licm_swarm.config import ZenohConfig

ENV_MODE = "LICM_ZENOH_MODE"
ENV_CONNECT = "LICM_ZENOH_CONNECT"
ENV_LISTEN = "LICM_ZENOH_LISTEN"


@dataclass(frozen=True)
class Endpoints:
    """How one process joins the Zenoh network."""

    mode: str = "peer"  # peer | client | router
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    connect_timeout_ms: int = 10_000  # how long to wait for a router/peer that is not up yet
    extra: tuple[tuple[str, str], ...] = field(default=())  # (json5 path, json5 value) pairs
    # a secure run (licm_swarm/secure.py): this role's credentials directory (a child of ``up``: the
    # directory made by ``secure init``, which it resolves to its own); TLS, mTLS, user/password, ACL
    secure: str | None = None

    def with_env(self, env: Mapping[str, str] | None = None) -> Endpoints:
        env = os.environ if env is None else env
        out = self
        if env.get(ENV_MODE):
            out = replace(out, mode=env[ENV_MODE])
        if env.get(ENV_CONNECT):
            out = replace(out, connect=_split(env[ENV_CONNECT]))
        if env.get(ENV_LISTEN):
            out = replace(out, listen=_split(env[ENV_LISTEN]))
        return out

    def to_args(self) -> list[str]:
        """Command-line flags that recreate these endpoints in a child process."""
        args = ["--mode", self.mode]
        for ep in self.connect:
            args += ["--connect", ep]
        for ep in self.listen:
            args += ["--listen", ep]
        if self.secure:
            args += ["--secure", self.secure]
        return args


def role_endpoints(
    zenoh_config: ZenohConfig,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    wait_s: float | None = None,
    env: dict[str, str] | None = None,
) -> Endpoints:
    """Endpoints of a role process: the scenario's [zenoh] section, then the environment, then flags."""
    ep = Endpoints(
        mode=zenoh_config.mode,
        connect=tuple(zenoh_config.connect),
        listen=tuple(zenoh_config.listen),
        multicast_scouting=zenoh_config.multicast_scouting,
    ).with_env(env)
    if mode:
        ep = replace(ep, mode=mode)
    if connect:
        ep = replace(ep, connect=tuple(connect))
    if listen:
        ep = replace(ep, listen=tuple(listen))
    if wait_s is not None:
        ep = replace(ep, connect_timeout_ms=int(wait_s * 1000))
    return ep


def _split(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def make_config(ep: Endpoints) -> zenoh.Config:
    """A ``zenoh.Config`` for these endpoints (multicast scouting off unless enabled)."""
    if ep.mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode {ep.mode!r}: use peer, client or router")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(ep.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(ep.multicast_scouting))
    conf.insert_json5("connect/endpoints", json.dumps(list(ep.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(ep.listen)))
    # wait for a router or peer that is not up yet instead of failing at once
    conf.insert_json5("connect/timeout_ms", json.dumps(ep.connect_timeout_ms))
    conf.insert_json5("connect/exit_on_failure", "true")
    if ep.secure:
        from licm_swarm import secure

        plain = secure.insecure_endpoints([*ep.connect, *ep.listen])
        if plain:
            raise ValueError(f"a secure session takes only tls/ endpoints, not {', '.join(plain)}")
        for path, value in secure.zenoh_settings(secure.resolve(ep.secure, None)):
            conf.insert_json5(path, value)
    for path, value in ep.extra:
        conf.insert_json5(path, value)
    return conf


class AccessRefused(zenoh.ZError):  # type: ignore[misc]  # final in the stubs only: subclassing works
    """A secure session that the router (or this role, the router's certificate) refused: exit 2, not 3."""


PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")


def endpoint_problem(text: str, listening: bool = False) -> str | None:
    """Why ``text`` is not a Zenoh endpoint (``PROTOCOL/ADDRESS``, e.g. ``tcp/10.0.0.1:7447``), or None."""
    proto, sep, address = text.partition("/")
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    if not sep or not address:
        return "expected PROTOCOL/ADDRESS, e.g. tcp/10.0.0.1:7447"
    if proto not in PROTOCOLS:
        return f"unknown protocol {proto!r}; use one of {', '.join(PROTOCOLS)}"
    if proto in _HOST_PORT:
        host, colon, port = address.rpartition(":")
        if not colon or not host or not port.isdigit() or not (0 if listening else 1) <= int(port) <= 65535:
            return f"expected {proto}/HOST:PORT with a port in {0 if listening else 1}..65535, e.g. {proto}/10.0.0.1:7447"
    return None


def _clean(text: str) -> str:
    """A Zenoh error without the Rust source locations it carries (`` at /path/file.rs:12.``)."""
    return re.sub(r"\s+at\s+/\S+?\.rs:\d+\.?", "", text).strip().rstrip(".")


_role: str | None = None  # set by a role started by hand: open_session then says what it does
_waits_for = ""


def announce(role: str | None, waits_for: str = "") -> None:
    """Make :func:`open_session` print (stderr) one line when it starts connecting and one when
    connected, with what the role then waits for."""
    global _role, _waits_for
    _role, _waits_for = role, waits_for


def open_session(ep: Endpoints) -> zenoh.Session:
    """Open a session; a failure is a :class:`zenoh.ZError` with a one-line message that names the endpoints."""
    conf = make_config(ep)
    waits_for = _waits_for
    where = (f"connecting to {', '.join(ep.connect)} (up to {ep.connect_timeout_ms / 1000:g} s)" if ep.connect else "")
    if ep.listen:
        where += ("; " if where else "") + f"listening on {', '.join(ep.listen)}"
    if _role:
        print(f"licm-swarm {_role}: starting, Zenoh {ep.mode}" + (f", {where}" if where else ""), file=sys.stderr, flush=True)
    if ep.secure and _role and ep.connect:
        _preflight(ep)  # a role started by hand: a certificate the router refuses is said at once, not after --wait
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        detail = _clean(str(exc))
        if ep.secure and ep.connect:
            from licm_swarm import secure

            creds = secure.resolve(ep.secure, None)
            why = next((w for w in (secure.diagnose(e, creds, settle=0.5) for e in ep.connect) if w), None)
            if why:
                raise AccessRefused(why) from None
        if "Unable to connect" in detail and ep.connect:
            raise zenoh.ZError(f"cannot connect to {', '.join(ep.connect)} within {ep.connect_timeout_ms / 1000:g} s "
                               f"(is the router or peer up and reachable?)") from None
        raise zenoh.ZError(detail) from None
    if _role:
        print(f"licm-swarm {_role}: " + (f"connected to {', '.join(ep.connect)}" if ep.connect else "session open")
              + (f"; waiting for {waits_for}" if waits_for else ""), file=sys.stderr, flush=True)
    return session


def _preflight(ep: Endpoints) -> None:
    """A TLS handshake with this role's certificate before Zenoh's own retries: a router that is not
    this run's, or refuses the certificate, is an :class:`AccessRefused` now (one that is not up yet passes)."""
    from licm_swarm import secure

    assert ep.secure is not None
    creds = secure.resolve(ep.secure, None)
    for e in ep.connect:
        why = secure.diagnose(e, creds, timeout=1.0, settle=0.2)
        if why and " refused the session " not in why:  # the password is only judged by Zenoh's own handshake
            raise AccessRefused(why)


@contextlib.contextmanager
def closing(session: zenoh.Session, log: logging.Logger) -> Iterator[zenoh.Session]:
    """``with closing(session, log):`` closes the session at the end; a close that fails (Zenoh's
    "close operation timed out" when the network is gone or overloaded) is one warning line, not a
    traceback over a run that already ended."""
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            log.warning("closing the Zenoh session: %s", _clean(str(exc)))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on ``host`` (the OS picks it; runs never collide)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
