"""The run key and its tags (licm_swarm/auth.py)."""

from __future__ import annotations

import os
import stat

import pytest

from licm_swarm import auth


def test_a_tag_binds_the_key_the_key_expression_and_the_payload():
    a, b = auth.Auth(auth.new_key()), auth.Auth(auth.new_key())
    key, payload = "licm/r1/agent/1/cmd", b"\x81\xa1k\x05"
    tag = a.tag(key, payload)
    assert len(tag) == auth.TAG_BYTES and a.verify(key, payload, tag)
    assert not a.verify("licm/r1/agent/2/cmd", payload, tag)  # another agent's key
    assert not a.verify("licm/r2/agent/1/cmd", payload, tag)  # another run
    assert not a.verify(key, payload + b"\x00", tag)
    assert not b.verify(key, payload, tag)  # another run's key
    assert not a.verify(key, payload, None) and not a.verify(key, payload, tag[:-1]) and not a.verify(key, payload, b"")
    assert not auth.Auth(None).verify(key, payload, tag)  # an observer checks nothing as valid
    with pytest.raises(ValueError):
        auth.Auth(None).tag(key, payload)


def test_key_files_are_private_and_never_overwritten(tmp_path, monkeypatch):
    monkeypatch.delenv(auth.ENV_KEY, raising=False)
    monkeypatch.delenv(auth.ENV_KEY_FILE, raising=False)
    path = tmp_path / "run.key"
    key = auth.write_key_file(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and auth.load_key(path) == key
    with pytest.raises(FileExistsError):
        auth.write_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(auth.NoKey, match="chmod 600"):
        auth.load_key(path)
    with pytest.raises(auth.NoKey, match="--key-file") as err:
        auth.load_key(None, None)
    assert key.hex() not in str(err.value)
    bad = tmp_path / "bad.key"
    bad.write_text("not hex")
    os.chmod(bad, 0o600)
    with pytest.raises(auth.NoKey, match="hex"):
        auth.load_key(bad)
    # a role started by up: the key in its environment, cleared as it is read
    monkeypatch.setenv(auth.ENV_KEY, key.hex())
    assert auth.load_key(None) == key and auth.ENV_KEY not in os.environ
    # secure init's run.key in the role's credentials directory
    creds = tmp_path / "creds"
    creds.mkdir()
    auth.write_key_file(creds / auth.KEY_FILE_NAME, key)
    assert auth.load_key(None, creds) == key
