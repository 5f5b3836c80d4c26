"""``licm-swarm secure init``: the files it writes, read back (certificates, permissions, access rules)."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from licm_swarm import secure
from licm_swarm.zsession import Endpoints

CLI = [sys.executable, "-m", "licm_swarm.cli"]


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    d = tmp_path_factory.mktemp("secure") / "creds"
    res = subprocess.run([*CLI, "secure", "init", str(d), "--shape", "square", "--run-id", "exp1", "--host", "world",
                          "--host", "10.1.2.3"], capture_output=True, text=True, timeout=60)
    return d, res


def cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def cn(c: x509.Certificate) -> str:
    return str(c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def test_init_writes_a_ca_signed_certificate_and_a_password_per_role(made):
    d, res = made
    assert res.returncode == 0, res.stderr
    roles = ["router", "world", "supervisor", "agent-1", "agent-2", "agent-3", "agent-4", "observer"]
    assert sorted(p.name for p in d.iterdir() if p.is_dir()) == sorted(roles)
    manifest = json.loads((d / "manifest.json").read_text())
    # the --host names beside loopback, kept so that this machine can run them too
    assert manifest["run_id"] == "exp1" and manifest["agents"] == 4 and manifest["hosts"] == ["localhost", "127.0.0.1", "world", "10.1.2.3"]
    ca = cert(d / "router" / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in roles:
        c = cert(d / role / "cert.pem")
        assert (d / role / "ca.pem").read_bytes() == (d / "router" / "ca.pem").read_bytes()
        c.verify_directly_issued_by(ca)  # raises if another key signed it
        assert cn(c) == role  # the router's access rules match this name
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in eku
        assert json.loads((d / role / "role.json").read_text())["role"] == role
    san = cert(d / "router" / "cert.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "world"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1", "10.1.2.3"]
    # a password per role, distinct, and the router's dictionary holds exactly those
    pw = {r: (d / r / "password").read_text() for r in roles if r != "router"}
    assert len(set(pw.values())) == len(pw) and all(len(p) >= 24 for p in pw.values())
    users = dict(line.split(":", 1) for line in (d / "router" / "users").read_text().splitlines())
    assert users == pw
    assert not list(d.rglob("ca.key")) and not any("CA" in p.name for p in d.rglob("*"))  # the CA key is not kept


def test_secrets_are_private_and_never_printed(made):
    d, res = made
    assert secure.permissions_problems(d) == []
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    secrets_ = [p for p in d.rglob("*") if p.name in secure.SECRET_FILES]
    # a key per role, a password per client role, the router's dictionary, the run key of every role but the observer
    assert len(secrets_) == 8 + 7 + 1 + 7
    keys = {(p.parent.name, p.read_bytes()) for p in secrets_ if p.name == "run.key"}
    assert len({k for _, k in keys}) == 1 and "observer" not in {r for r, _ in keys}
    for p in secrets_:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    printed = res.stdout + res.stderr
    assert "PRIVATE KEY" not in printed and len(printed.splitlines()) == 1
    for r in ("world", "supervisor", "agent-1"):
        assert (d / r / "password").read_text() not in printed
    assert b"PRIVATE KEY" in (d / "agent-1" / "key.pem").read_bytes()


def test_access_rules_read_back_are_least_privilege(made):
    d, _ = made
    acl = json.loads((d / "router" / "acl.json").read_text())
    assert acl == secure.acl_rules("exp1", 4)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())  # deny by default: only allows are listed
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["agent-2"] == {"id": "agent-2", "cert_common_names": ["agent-2"], "usernames": ["agent-2"]}

    def allowed(role: str, flow: str, message: str) -> set[str]:
        policy = next(p for p in acl["policies"] if p["subjects"] == [role])
        return {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]
                if flow in rules[rid]["flows"] and message in rules[rid]["messages"]}

    p = "licm/exp1"
    for i in range(1, 5):
        me = f"agent-{i}"
        assert allowed(me, "ingress", "put") == {f"{p}/agent/{i}/pose", f"{p}/agent/{i}/cmd"}
        assert allowed(me, "ingress", "liveliness_token") == {f"{p}/alive/agent/{i}"}
        assert allowed(me, "ingress", "declare_subscriber") == {f"{p}/world/*/{i}", f"{p}/ctl"}
        assert allowed(me, "ingress", "declare_queryable") == {f"{p}/scenario/{me}"}
        assert allowed(me, "egress", "put") == {f"{p}/world/state/{i}", f"{p}/world/rx/{i}", f"{p}/ctl"}
        assert allowed(me, "ingress", "delete") == set()
        # of the others' declarations only those it needs: the world's subscriber to what it puts, the tokens it watches
        assert allowed(me, "egress", "declare_subscriber") == {f"{p}/agent/*/*"}
        assert allowed(me, "egress", "liveliness_token") == {f"{p}/alive/world", f"{p}/alive/agent/*"}
    assert allowed("supervisor", "ingress", "put") == {f"{p}/ctl"}
    assert allowed("supervisor", "ingress", "liveliness_token") == set()
    assert allowed("world", "ingress", "put") == {f"{p}/world/state/*", f"{p}/world/rx/*", f"{p}/telemetry", f"{p}/status"}
    assert allowed("world", "ingress", "liveliness_token") == {f"{p}/alive/world"}
    # outside followers read: no put, no query, no queryable, a token under observer/ only
    assert allowed("observer", "ingress", "declare_subscriber") == {f"{p}/telemetry", f"{p}/status"}
    for kind in ("put", "query", "declare_queryable", "reply", "delete"):
        assert allowed("observer", "ingress", kind) == set(), kind
    assert allowed("observer", "ingress", "liveliness_token") == {f"{p}/observer/*"}
    # nothing anywhere outside the run's prefix
    assert all(k.startswith(f"{p}/") for r in rules.values() for k in r["key_exprs"])


def test_resolve_names_the_problem(made, tmp_path):
    d, _ = made
    assert secure.resolve(d, "agent-3").directory == d / "agent-3"
    assert secure.resolve(d / "agent-3", "agent-3").role == "agent-3"  # one role's own directory (a compose mount)
    with pytest.raises(secure.SecureError, match="no such directory"):
        secure.resolve(tmp_path / "missing", "world")
    with pytest.raises(secure.SecureError, match="credentials of 'agent-3', not of agent-2"):
        secure.resolve(d / "agent-3", "agent-2")
    with pytest.raises(secure.SecureError, match="no credentials for agent-9"):
        secure.resolve(d, "agent-9")
    with pytest.raises(secure.SecureError, match="made for run id 'exp1' with 4 agents"):
        secure.check_run(secure.resolve(d, "world"), "exp2", 4)
    ep = secure.role_endpoints(Endpoints(mode="client", connect=("tls/world:7447",)), d, "agent-1", "exp1", 4)
    assert ep.secure == str(d / "agent-1")
    with pytest.raises(secure.SecureError, match="not TLS"):
        secure.role_endpoints(Endpoints(mode="client", connect=("tcp/world:7447",)), d, "agent-1")
    with pytest.raises(secure.SecureError, match="one router"):
        secure.role_endpoints(Endpoints(mode="peer"), d, "agent-1")
    assert secure.role_endpoints(Endpoints(mode="router", listen=("tls/0.0.0.0:7447",)), d, "world").secure == str(d / "router")


def test_init_refuses_a_used_directory_and_bad_hosts(made, tmp_path):
    d, _ = made
    with pytest.raises(secure.SecureError, match="not an empty directory"):
        secure.init(d, "exp1", 4)
    with pytest.raises(secure.SecureError, match="not a host name"):
        secure.init(tmp_path / "x", "exp1", 4, hosts=["bad host"])
    res = subprocess.run([*CLI, "secure", "init", str(d), "--shape", "square"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "not an empty directory" in res.stderr


def test_host_keeps_loopback_unless_told_otherwise_and_up_checks_the_names_before_it_starts(tmp_path: Path) -> None:
    """The README's ``secure init DIR --host 10.0.0.1`` still runs here; a directory without loopback is
    refused by ``up --secure-dir`` in one line, before any process or run directory exists."""
    lan = tmp_path / "lan"
    res = subprocess.run([*CLI, "secure", "init", str(lan), "--shape", "triangle", "--host", "10.0.0.1", "--no-loopback"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert secure.certificate_hosts(secure.resolve(lan, secure.ROUTER)) == ["10.0.0.1"]
    out = tmp_path / "run"
    res = subprocess.run([*CLI, "up", "--shape", "triangle", "--secure-dir", str(lan), "--out", str(out)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert "names 10.0.0.1, not 127.0.0.1" in res.stderr and not out.exists()
    both = tmp_path / "both"
    subprocess.run([*CLI, "secure", "init", str(both), "--shape", "triangle", "--host", "10.0.0.1"], check=True, capture_output=True,
                   timeout=60)
    creds = secure.resolve(both, secure.ROUTER)
    assert secure.certificate_hosts(creds) == ["localhost", "127.0.0.1", "10.0.0.1"]
    secure.check_hosts(creds, {"127.0.0.1": "up", "10.0.0.1": "--listen"}, "x")  # what up checks, passes
    with pytest.raises(secure.SecureError, match="not 10.9.9.9"):
        secure.check_hosts(creds, {"10.9.9.9": "--listen"}, "x")


def test_the_credentials_directory_is_ignored_by_git(tmp_path: Path) -> None:
    """Made inside a repository (the README's example), its private keys never show up as files to commit."""
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True, timeout=30)
    res = subprocess.run([*CLI, "secure", "init", str(tmp_path / "creds"), "--shape", "triangle"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    status = subprocess.run(["git", "-C", str(tmp_path), "status", "--porcelain", "--untracked-files=all"], capture_output=True,
                            text=True, check=True, timeout=30)
    assert status.stdout == ""
    assert (tmp_path / "creds" / "agent-1" / "key.pem").is_file()
