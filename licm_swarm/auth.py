"""The run key: every message of a run carries a MAC that only the run's roles can make.

Anyone on the Zenoh network can read a run (the payloads are unchanged: outside followers need
nothing); only the holders of the run's key can write to it.  Every put and every seal answer of
a role carries a tag in its Zenoh *attachment*: the first :data:`TAG_BYTES` bytes of keyed BLAKE2b
over the key expression and the payload (liveliness tokens cannot carry one: docs/protocol.md).  The key expression holds the run id
(``licm/<run>/...``), so a message copied onto another key or into another run does not verify;
the key itself is made fresh for every run.  A receiver drops a message whose tag is missing or
wrong and counts it as ``unauthenticated``.

Where the key comes from (:func:`load_key`):

- ``up`` makes a random key and hands it to the roles it starts through the launcher's request
  pipe; the forked role finds it in its environment (:data:`ENV_KEY`), which it clears at once.
  It never appears in argv, a log, the run directory or the output.
- roles started by hand (``licm-swarm world | agent | supervise``) read a key file:
  ``--key-file FILE`` (env :data:`ENV_KEY_FILE`), made once with ``licm-swarm key FILE`` and given
  to every role of the run; or, in a secure run, the ``run.key`` that ``secure init`` writes into
  each role's credentials directory.  The file must not be readable by others (mode 0600).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path
from typing import Any

ENV_KEY = "LICM_RUN_KEY"  # hex; set by the launcher in a forked role, cleared by load_key
ENV_KEY_FILE = "LICM_KEY_FILE"
KEY_BYTES = 32
TAG_BYTES = 16
KEY_FILE_NAME = "run.key"  # in a role's credentials directory (secure init)


class NoKey(Exception):
    """No usable run key: one line naming the file (never its contents), exit 2."""


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key_file(path: Path, key: bytes | None = None) -> bytes:
    """A new key file (mode 0600 from its creation; an existing file is refused, never overwritten)."""
    key = new_key() if key is None else key
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(path, 0o600)
    return key


def read_key_file(path: Path) -> bytes:
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
        text = path.read_text().strip()
    except OSError as exc:
        raise NoKey(f"run key {path}: cannot read it ({exc.strerror or exc})") from None
    if mode & 0o077:
        raise NoKey(f"run key {path}: mode {mode:o} lets others read it; chmod 600 {path}")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise NoKey(f"run key {path}: not a key made by `licm-swarm key` (hex digits)") from None
    if len(key) < 16:
        raise NoKey(f"run key {path}: too short ({len(key)} bytes; at least 16)")
    return key


def load_key(key_file: Path | str | None = None, secure_dir: Path | str | None = None) -> bytes:
    """This role's run key: from the launcher (the environment, cleared now), else ``key_file``
    (or env :data:`ENV_KEY_FILE`), else ``run.key`` in the role's credentials directory."""
    text = os.environ.pop(ENV_KEY, "")
    if text:
        try:
            return bytes.fromhex(text)
        except ValueError:
            raise NoKey(f"{ENV_KEY}: not hex") from None
    path = key_file or os.environ.get(ENV_KEY_FILE) or None
    if path is None and secure_dir is not None and (Path(secure_dir) / KEY_FILE_NAME).is_file():
        path = Path(secure_dir) / KEY_FILE_NAME
    if path is None:
        raise NoKey("no run key: give every role of the run the same key file, --key-file FILE "
                        f"(env {ENV_KEY_FILE}; make one with: licm-swarm key FILE), or --secure DIR from secure init")
    return read_key_file(Path(path))


class Auth:
    """Tags and checks of one run's messages; ``key`` None: an outside observer (reads, tags nothing)."""

    def __init__(self, key: bytes | None) -> None:
        self.key = key
        # per key expression, a hasher that has taken the key and the key expression: a message
        # then costs one copy and one update
        self._base: dict[str, Any] = {}

    def _hasher(self, key_expr: str) -> Any:
        h = self._base.get(key_expr)
        if h is None:
            if self.key is None:
                raise ValueError("no run key: this session cannot tag messages")
            h = hashlib.blake2b(key=self.key, digest_size=TAG_BYTES, person=b"licm-swarm/v1")
            h.update(key_expr.encode() + b"\0")
            if len(self._base) < 4096:  # a run's own keys only: never grows with hostile input
                self._base[key_expr] = h
        return h

    def tag(self, key_expr: str, payload: bytes) -> bytes:
        h = self._hasher(key_expr).copy()
        h.update(payload)
        return h.digest()

    def verify(self, key_expr: str, payload: bytes, tag: Any) -> bool:
        """``tag``: a sample's attachment (``zenoh.ZBytes`` or None) or bytes."""
        if tag is None or self.key is None:
            return False
        raw = tag if isinstance(tag, bytes) else tag.to_bytes()
        if len(raw) != TAG_BYTES:
            return False
        return hmac.compare_digest(self.tag(key_expr, payload), raw)

    def sample_ok(self, sample: Any) -> bool:
        """A Zenoh sample (or reply) carries this run's tag for its key expression and payload."""
        return self.verify(str(sample.key_expr), sample.payload.to_bytes(), sample.attachment)


class Publisher:
    """A declared Zenoh publisher whose every put carries the tag (``put(payload)`` as before)."""

    __slots__ = ("_auth", "_key", "_pub")

    def __init__(self, pub: Any, auth: Auth) -> None:
        self._pub, self._auth = pub, auth
        self._key = str(pub.key_expr)

    def put(self, payload: bytes) -> None:
        self._pub.put(payload, attachment=self._auth.tag(self._key, payload))

    def undeclare(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self._pub.undeclare()


def put(session: Any, auth: Auth, key_expr: str, payload: bytes) -> None:
    """``session.put`` with the tag."""
    session.put(key_expr, payload, attachment=auth.tag(key_expr, payload))
