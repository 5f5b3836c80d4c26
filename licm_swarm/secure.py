"""Secure runs: the credentials directory (``licm-swarm secure init DIR``) and the Zenoh settings it gives each role.

A secure run is router-based: every role is a Zenoh *client* of one router over TLS with a client
certificate (mTLS; the certificate's common name is the role: ``world``, ``supervisor``,
``agent-3``) *and* a user/password; the router verifies both and enforces access-control rules
generated from the scenario (deny by default, least privilege per role).  Layout of ``DIR``::

    DIR/manifest.json          run id, agents, router host names (no secrets)
    DIR/router/                ca.pem, cert.pem, key.pem (0600), users (0600: user:password lines), acl.json
    DIR/world/, DIR/supervisor/, DIR/agent-1/ ...
                               ca.pem, cert.pem, key.pem (0600), password (0600), role.json

Each role's directory is all that role needs (compose mounts just that one).  The CA's private
key is not kept: it signs the certificates during ``init`` and is dropped, so nothing can later
sign a new role into the run; run ``init`` again for another fleet.  Nothing secret is ever
printed or logged: errors name files, never their contents.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import secrets
import socket
import ssl
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from licm_swarm.zsession import Endpoints

ENV_SECURE_DIR = "LICM_SECURE_DIR"
MANIFEST = "manifest.json"
ROLE_FILE = "role.json"
RUN_KEY = "run.key"  # licm_swarm/auth.py KEY_FILE_NAME
ROUTER = "router"
OBSERVER = "observer"  # the credentials of outside followers: read-only (acl_rules)
DEFAULT_HOSTS = ("localhost", "127.0.0.1", ROUTER, "world")  # compose's router / world service names
# kept beside the --host names (unless --no-loopback): the machine that made the credentials can still run them (up --secure-dir)
LOOPBACK_HOSTS = ("localhost", "127.0.0.1")
DEFAULT_DAYS = 30


class SecureError(Exception):
    """A credentials directory that cannot be used (missing, unreadable, another run): one line, exit 2."""


def role_names(n: int) -> list[str]:
    return ["world", "supervisor", *(f"agent-{i}" for i in range(1, n + 1))]


# -- generation ------------------------------------------------------------------------------------


def _write(path: Path, data: bytes, secret: bool) -> None:
    """Create ``path`` with its final mode from the start (a key is never readable by others, not even briefly)."""
    mode = 0o600 if secret else 0o644
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # the umask may have taken bits off a public file


def _mkdir(path: Path) -> None:
    path.mkdir(mode=0o700)
    os.chmod(path, 0o700)


def init(directory: Path, run_id: str, n: int, hosts: list[str] | tuple[str, ...] = DEFAULT_HOSTS, days: int = DEFAULT_DAYS) -> list[str]:
    """Generate everything a secure run needs into ``directory`` (new or empty); returns the files written (names only)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    from licm_swarm.wire import check_run_id

    check_run_id(run_id)
    if not 1 <= n <= 1000:
        raise SecureError(f"agents: {n}: 1..1000")
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise SecureError(f"{directory}: exists and is not an empty directory; give a new one")
    hosts = [h for h in dict.fromkeys(hosts) if h]
    for h in hosts:
        if not _is_ip(h) and not all(part and len(part) <= 63 and part.replace("-", "").isalnum() for part in h.split(".")):
            raise SecureError(f"--host {h!r}: not a host name or IP address")
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(directory, 0o700)
    now = dt.datetime.now(dt.timezone.utc)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)  # 5 min: clocks of other machines

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"licm-swarm run {run_id}"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"licm-swarm CA {run_id}")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    ca_pem = ca.public_bytes(serialization.Encoding.PEM)

    def leaf(cn: str, server: bool) -> tuple[bytes, bytes]:
        key = ec.generate_private_key(ec.SECP256R1())
        sans: list[x509.GeneralName] = [x509.DNSName(cn)]
        if server:
            sans = [x509.IPAddress(ipaddress.ip_address(h)) if _is_ip(h) else x509.DNSName(h) for h in hosts]
        usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if server else [ExtendedKeyUsageOID.CLIENT_AUTH]
        cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                                             encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        return cert.public_bytes(serialization.Encoding.PEM), pem_key(key)

    roles = [*role_names(n), OBSERVER]
    passwords = {r: secrets.token_urlsafe(24) for r in roles}
    written: list[str] = []

    def put(rel: str, data: bytes, secret: bool = False) -> None:
        _write(directory / rel, data, secret)
        written.append(rel)

    _mkdir(directory / ROUTER)
    cert, key = leaf(ROUTER, server=True)
    put(f"{ROUTER}/ca.pem", ca_pem)
    put(f"{ROUTER}/cert.pem", cert)
    put(f"{ROUTER}/key.pem", key, secret=True)
    put(f"{ROUTER}/users", "".join(f"{r}:{passwords[r]}\n" for r in roles).encode(), secret=True)
    put(f"{ROUTER}/acl.json", (json.dumps(acl_rules(run_id, n), indent=1) + "\n").encode())
    put(f"{ROUTER}/{ROLE_FILE}", _role_json(ROUTER, run_id, n))
    run_key = secrets.token_bytes(32).hex().encode() + b"\n"  # the run's MAC key (licm_swarm/auth.py), the same in every role's part
    put(f"{ROUTER}/{RUN_KEY}", run_key, secret=True)
    for r in roles:
        _mkdir(directory / r)
        cert, key = leaf(r, server=False)
        put(f"{r}/ca.pem", ca_pem)
        put(f"{r}/cert.pem", cert)
        put(f"{r}/key.pem", key, secret=True)
        put(f"{r}/password", passwords[r].encode(), secret=True)
        put(f"{r}/{ROLE_FILE}", _role_json(r, run_id, n))
        if r != OBSERVER:  # an observer reads: it never holds the key that makes a run's messages
            put(f"{r}/{RUN_KEY}", run_key, secret=True)
    manifest = {"run_id": run_id, "agents": n, "hosts": hosts, "roles": [ROUTER, *roles],
                "not_after": end.isoformat(timespec="seconds")}
    put(MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())
    # private keys: never committed, wherever the directory was made (the README's example makes it in the repository)
    put(".gitignore", b"# licm-swarm secure init: private keys and passwords, never to be committed\n*\n")
    return written


def certificate_hosts(creds: Credentials) -> list[str]:
    """The names and addresses the router's certificate is valid for (its subjectAltName)."""
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(creds.file("cert.pem").read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (OSError, ValueError, x509.ExtensionNotFound) as exc:
        raise SecureError(f"--secure {creds.directory}: cannot read the router's certificate: {exc}") from None
    return [*san.get_values_for_type(x509.DNSName), *(str(a) for a in san.get_values_for_type(x509.IPAddress))]


def endpoint_host(endpoint: str) -> str | None:
    """The host of a ``tls/HOST:PORT`` endpoint (None for another protocol or a wildcard address, which names no host)."""
    proto, _, address = endpoint.partition("/")
    host = address.split("?")[0].rpartition(":")[0].strip("[]")
    return host if proto == "tls" and host and host not in ("0.0.0.0", "::") else None


def check_hosts(creds: Credentials, hosts: dict[str, str], label: str) -> None:
    """Every host the router is reached at (``hosts``: host -> what reaches it there) is a name of its
    certificate: else every client aborts with "IP address mismatch" once every process has started."""
    names = certificate_hosts(creds)
    for host, where in hosts.items():
        same = host in names or (_is_ip(host) and any(_is_ip(h) and ipaddress.ip_address(h) == ipaddress.ip_address(host) for h in names))
        if not same:
            raise SecureError(f"{label}: the router's certificate names {', '.join(names)}, not {host} ({where}); make the "
                              f"credentials with: licm-swarm secure init DIR --host ... (localhost and 127.0.0.1 are kept "
                              f"unless --no-loopback)")


def _role_json(role: str, run_id: str, n: int) -> bytes:
    return (json.dumps({"role": role, "run_id": run_id, "agents": n}) + "\n").encode()


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


# -- access control --------------------------------------------------------------------------------

# Zenoh's ACL message kinds (eclipse-zenoh 1.10); "ingress" is what the router takes from a client,
# "egress" what it sends to that client.  A rule allows a message when one of its key expressions
# *includes* the message's key expression (so a rule for a wildcard declaration names the wildcard).


def acl_rules(run_id: str, n: int) -> dict[str, Any]:
    """The router's ``access_control`` block for a run of ``n`` agents: deny by default; per role,
    exactly the keys it puts, subscribes, queries and answers (docs/protocol.md), nothing else."""
    p = f"licm/{run_id}"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> str:
        rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys})
        return rid

    def role(name: str, ingress: list[tuple[list[str], list[str]]], egress: list[tuple[list[str], list[str]]]) -> None:
        ids = [rule(f"{name}-in-{j}", "ingress", m, k) for j, (m, k) in enumerate(ingress)]
        ids += [rule(f"{name}-out-{j}", "egress", m, k) for j, (m, k) in enumerate(egress)]
        # both the certificate's name and the user name must be the role's (a subject is their AND)
        subjects.append({"id": name, "cert_common_names": [name], "usernames": [name]})
        policies.append({"id": name, "rules": ids, "subjects": [name]})

    # Declarations a role must learn of (egress), and only those: a declared publisher sends its puts
    # to the router only while it knows of a matching subscriber, a liveliness subscriber sees the
    # tokens the router tells it of, a query goes where queryables are known.
    def seen(subscribers: list[str], tokens: list[str]) -> list[tuple[list[str], list[str]]]:
        return [(["declare_subscriber"], subscribers), (["liveliness_token"], tokens), (["declare_queryable"], [f"{p}/scenario/*"])]

    role("world",
         ingress=[(["put"], [f"{p}/world/state/*", f"{p}/world/rx/*", f"{p}/telemetry", f"{p}/status"]),
                  (["declare_subscriber"], [f"{p}/agent/*/*", f"{p}/ctl"]),
                  (["declare_liveliness_subscriber"], [f"{p}/alive/agent/*"]),
                  (["liveliness_token"], [f"{p}/alive/world"]),
                  (["declare_queryable", "reply"], [f"{p}/scenario/world"]),
                  (["query"], [f"{p}/scenario/*"])],
         egress=[*seen([f"{p}/world/*/*", f"{p}/telemetry", f"{p}/status"], [f"{p}/alive/agent/*"]),
                 (["put"], [f"{p}/agent/*/*", f"{p}/ctl"]),
                 (["reply"], [f"{p}/scenario/*"]), (["query"], [f"{p}/scenario/world", f"{p}/scenario/*"])])
    role("supervisor",
         ingress=[(["put"], [f"{p}/ctl"]),
                  (["declare_subscriber"], [f"{p}/telemetry", f"{p}/status"]),
                  (["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/**", f"{p}/observer/**"]),
                  (["query"], [f"{p}/scenario/*"])],
         egress=[*seen([f"{p}/ctl"], [f"{p}/alive/**", f"{p}/observer/**"]),
                 (["put"], [f"{p}/telemetry", f"{p}/status"]), (["reply"], [f"{p}/scenario/*"])])
    for i in range(1, n + 1):
        me = f"agent-{i}"
        role(me,
             ingress=[(["put"], [f"{p}/agent/{i}/pose", f"{p}/agent/{i}/cmd"]),
                      (["declare_subscriber"], [f"{p}/world/*/{i}", f"{p}/ctl"]),
                      (["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/world", f"{p}/alive/agent/*"]),
                      (["liveliness_token"], [f"{p}/alive/agent/{i}"]),
                      (["declare_queryable", "reply"], [f"{p}/scenario/{me}"]),
                      (["query"], [f"{p}/scenario/world"])],
             egress=[*seen([f"{p}/agent/*/*"], [f"{p}/alive/world", f"{p}/alive/agent/*"]),
                     (["put"], [f"{p}/world/state/{i}", f"{p}/world/rx/{i}", f"{p}/ctl"]),
                     (["reply"], [f"{p}/scenario/world"]), (["query"], [f"{p}/scenario/{me}", f"{p}/scenario/*"])])
    # outside followers: read the telemetry, the statuses and the tokens; declare their own token
    # under observer/ (up --wait-for); put, answer or query nothing
    role(OBSERVER,
         ingress=[(["declare_subscriber"], [f"{p}/telemetry", f"{p}/status"]),
                  (["declare_liveliness_subscriber", "liveliness_query"], [f"{p}/alive/**"]),
                  (["liveliness_token"], [f"{p}/observer/*"])],
         egress=[(["put"], [f"{p}/telemetry", f"{p}/status"]), (["liveliness_token"], [f"{p}/alive/**"])])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# -- using a directory -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Credentials:
    """One role's credentials directory, checked: the files are there and readable."""

    role: str
    directory: Path
    run_id: str
    agents: int

    def file(self, name: str) -> Path:
        return self.directory / name


def resolve(path: Path | str, role: str | None) -> Credentials:
    """``--secure PATH`` for ``role``: a directory made by ``init`` (its ``role/`` subdirectory is
    taken) or one role's own directory (``role`` None: whichever role it is); anything else is a
    :class:`SecureError` naming the path."""
    path = Path(path)
    if not path.is_dir():
        raise SecureError(f"--secure {path}: no such directory (make one with: licm-swarm secure init DIR)")
    role_dir = path if (path / ROLE_FILE).is_file() or role is None else path / role
    try:
        info = json.loads((role_dir / ROLE_FILE).read_text())
    except FileNotFoundError:
        raise SecureError(f"--secure {path}: no credentials for {role} (no {role_dir / ROLE_FILE}; made by secure init?)") from None
    except (OSError, ValueError) as exc:
        raise SecureError(f"--secure {path}: cannot read {role_dir / ROLE_FILE}: {getattr(exc, 'strerror', None) or exc}") from None
    got = info.get("role") if isinstance(info, dict) else None
    if not isinstance(got, str) or (role is not None and got != role):
        raise SecureError(f"--secure {role_dir}: holds the credentials of {got!r}, not of {role}")
    role = got
    needed = ["ca.pem", "cert.pem", "key.pem", *(["users", "acl.json"] if role == ROUTER else ["password"])]
    for name in needed:
        f = role_dir / name
        try:
            with open(f, "rb") as handle:
                handle.read(1)
        except OSError as exc:
            raise SecureError(f"--secure {role_dir}: cannot read {name}: {exc.strerror or exc}") from None
    return Credentials(role, role_dir, str(info.get("run_id")), int(info.get("agents") or 0))


def check_run(creds: Credentials, run_id: str, n: int) -> None:
    """The credentials were made for this run id and agent count (the ACL is generated from them)."""
    if creds.run_id != run_id or creds.agents != n:
        raise SecureError(f"--secure {creds.directory}: made for run id {creds.run_id!r} with {creds.agents} agents, "
                          f"but this is run {run_id!r} with {n} agents (licm-swarm secure init DIR --run-id ... --agents/--shape ...)")


def zenoh_settings(creds: Credentials) -> list[tuple[str, str]]:
    """(json5 path, json5 value) pairs for ``zenoh.Config.insert_json5``: TLS with mTLS, user/password, and on the router the ACL."""
    d = creds.directory
    tls = "transport/link/tls/"
    pairs = [(tls + "root_ca_certificate", json.dumps(str(d / "ca.pem"))), (tls + "enable_mtls", "true")]
    if creds.role == ROUTER:
        pairs += [(tls + "listen_certificate", json.dumps(str(d / "cert.pem"))),
                  (tls + "listen_private_key", json.dumps(str(d / "key.pem"))),
                  ("transport/auth/usrpwd/dictionary_file", json.dumps(str(d / "users"))),
                  ("access_control", (d / "acl.json").read_text())]
    else:
        pairs += [(tls + "connect_certificate", json.dumps(str(d / "cert.pem"))),
                  (tls + "connect_private_key", json.dumps(str(d / "key.pem"))),
                  ("transport/auth/usrpwd/user", json.dumps(creds.role)),
                  ("transport/auth/usrpwd/password", json.dumps((d / "password").read_text().strip()))]
    return pairs


def insecure_endpoints(endpoints: tuple[str, ...] | list[str]) -> list[str]:
    """The endpoints that are not TLS: a secure role refuses them."""
    return [e for e in endpoints if not e.startswith("tls/")]


def diagnose(endpoint: str, creds: Credentials, timeout: float = 3.0, settle: float | None = None) -> str | None:
    """Why a secure role could not join through ``endpoint`` (``tls/HOST:PORT``), found with a TLS
    handshake of its own: the router's certificate is not from this role's CA, the router refused
    this role's certificate, or (TLS fine) the router refused its user/password.  None when the
    router cannot be reached at all (the caller's message says that)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("?")[0].rpartition(":")
    if proto != "tls" or not port.isdigit():
        return None
    host = host.strip("[]")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        ctx.load_verify_locations(str(creds.file("ca.pem")))
        ctx.load_cert_chain(str(creds.file("cert.pem")), str(creds.file("key.pem")))
    except (OSError, ssl.SSLError) as exc:
        return f"cannot load this role's certificate or key from {creds.directory}: {getattr(exc, 'reason', None) or exc}"
    try:
        with socket.create_connection((host, int(port)), timeout) as raw, ctx.wrap_socket(raw, server_hostname=host) as tls:
            tls.settimeout(timeout if settle is None else settle)
            try:
                # TLS 1.3: the server judges the client's certificate after the handshake; a refusal comes as an alert here
                tls.recv(1)
            except TimeoutError:
                pass
    except ssl.SSLCertVerificationError as exc:
        return (f"the router at {endpoint} is not trusted: its certificate fails verification ({exc.verify_message}; "
                f"not signed by the CA in {creds.file('ca.pem')}, or not made for host {host!r})")
    except ssl.SSLError as exc:
        return f"the router at {endpoint} refused this role's certificate ({exc.reason}; signed by another run's CA?)"
    except OSError:
        return None
    return f"the router at {endpoint} accepted the TLS certificate but refused the session (wrong password for {creds.role}?)"


def permissions_problems(directory: Path) -> list[str]:
    """Files of ``directory`` that others could read though they hold secrets (for tests and a sanity check)."""
    out = []
    for f in sorted(directory.rglob("*")):
        mode = stat.S_IMODE(f.stat().st_mode)
        if f.is_dir() and mode & 0o077:
            out.append(f"{f}: directory mode {mode:o}")
        elif f.name in SECRET_FILES and mode & 0o077:
            out.append(f"{f}: mode {mode:o}")
    return out


def role_endpoints(ep: Endpoints, path: Path | str, role: str, run_id: str | None = None, n: int | None = None) -> Endpoints:
    """A role's :class:`licm_swarm.zsession.Endpoints` made secure with ``--secure PATH``: the role
    joins as a client of the router (or, in router mode, is the router: then it holds the ACL and
    uses ``router/``), over ``tls/`` endpoints only.  Contradictions are a :class:`SecureError`."""
    from dataclasses import replace

    if ep.mode == "peer":
        raise SecureError("--secure: a secure run goes through one router that holds the access rules: use --mode client "
                          "--connect tls/ROUTER:PORT" + (" (or --mode router --listen tls/HOST:PORT)" if role == "world" else ""))
    if ep.mode == "router" and role not in ("world", ROUTER):
        raise SecureError(f"--secure: {role} cannot be the router of a secure run; use --mode client --connect tls/ROUTER:PORT")
    plain = insecure_endpoints([*ep.connect, *ep.listen])
    if plain:
        raise SecureError(f"--secure: {', '.join(plain)} is not TLS; a secure run uses tls/HOST:PORT endpoints "
                          f"(e.g. tls/{plain[0].partition('/')[2] or 'HOST:PORT'})")
    creds = resolve(path, ROUTER if ep.mode == "router" else role)
    if run_id is not None and n is not None:
        check_run(creds, run_id, n)
    return replace(ep, secure=str(creds.directory))


SECRET_FILES = ("key.pem", "password", "users", RUN_KEY)


def drop_secrets(directory: Path) -> None:
    """Delete the private keys and passwords under ``directory`` (a run's own credentials, once the run is over)."""
    for f in directory.rglob("*"):
        if f.name in SECRET_FILES and f.is_file():
            f.unlink()
