"""``licm-swarm compose``: a docker-compose file for any scenario, printed as YAML.

The structure is the one of the committed ``docker-compose.yml`` (which is exactly what
``licm-swarm compose --shape triangle`` prints):

- ``world``: the world role *and* the Zenoh router (``--mode router --listen tcp/0.0.0.0:PORT``);
  it builds the image; it is healthy once its router port accepts connections;
- ``agent-1`` .. ``agent-N``: one agent process per container, ``--mode client --connect tcp/world:PORT``;
- ``supervisor``: ``supervise --connect tcp/world:PORT --out /runs/<run id>``, the results on the
  bind mount ``./runs:/runs``; ``docker compose up --abort-on-container-exit --exit-code-from
  supervisor`` exits with its status.

Every role gets the same scenario flags (``--shape``/``--agents``/``--config``/``--set``); a
``--config`` file is bind-mounted read-only into every container.  ``LICM_RUN_ID`` is set in
every service, ``${LICM_RUN_ID:-<default>}`` so that one variable changes the key prefix and the
results directory together.

The YAML is written by a tiny emitter (mappings, flow lists of scalars, scalars): no dependency.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import PurePosixPath
from typing import Any, Union

from licm_swarm.config import Scenario

DEFAULT_IMAGE = "licm-swarm:latest"
DEFAULT_PORT = 7447
CONFIG_DIR = "/etc/licm-swarm"  # where a --config file is mounted inside the containers
RUNS_DIR = "/runs"
SECRETS_DIR = "/run/secrets/licm-swarm"  # where a secure service finds its own credentials (read-only)
KEY_FILE = "/run/secrets/licm-run.key"  # where a plain service finds the run key (read-only)
STOP_GRACE = "60s"  # the supervisor may take this long to write its results after compose says stop

Yaml = Union[dict, list, str, int, float, bool, None]


def default_run_id(scenario: Scenario) -> str:
    """The scenario's name as a valid run id (letters, digits, '-', '_'; 1-64 characters)."""
    rid = re.sub(r"[^A-Za-z0-9_-]+", "-", scenario.name).strip("-")[:64]
    return rid or "run"


def _escape(text: str) -> str:
    """A user's string as a literal for compose (which interpolates ``$``)."""
    return text.replace("$", "$$")


def _host_path(path: str) -> str:
    """A bind-mount source: compose needs ``./`` (or ``/``) to tell a path from a volume name."""
    p = PurePosixPath(path.replace("\\", "/"))
    if p.is_absolute():
        return str(p)
    text = str(p)
    return text if text.startswith(("./", "../")) else f"./{text}"


def scenario_flags(shape: str | None, agents: int | None, config: str | None, overrides: list[str] | None) -> tuple[list[str], list[str]]:
    """(flags every role takes, bind mounts they need) for the scenario the user named."""
    flags: list[str] = []
    mounts: list[str] = []
    if shape is not None:
        flags += ["--shape", shape]
    if agents is not None:
        flags += ["--agents", str(agents)]
    if config is not None:
        inside = f"{CONFIG_DIR}/{PurePosixPath(config.replace(chr(92), '/')).name}"
        flags += ["--config", inside]
        mounts.append(f"{_escape(_host_path(config))}:{inside}:ro")
    for item in overrides or []:
        flags += ["--set", _escape(item)]
    return flags, mounts


def document(
    scenario: Scenario,
    shape: str | None = None,
    agents: int | None = None,
    config: str | None = None,
    overrides: list[str] | None = None,
    image: str = DEFAULT_IMAGE,
    port: int = DEFAULT_PORT,
    run_id: str | None = None,
    secure_dir: str | None = None,
) -> dict[str, Any]:
    """The compose document as plain data (what :func:`render` writes and compose reads back).

    ``secure_dir`` (a directory made by ``licm-swarm secure init``, for this run id): TLS endpoints,
    and each service mounts its own credentials only, read-only, at :data:`SECRETS_DIR`; every
    service runs as LICM_UID:LICM_GID, who must be the owner of those files (their keys are 0600);
    the run id is the one the access rules were made for, not a variable."""
    flags, mounts = scenario_flags(shape, agents, config, overrides)
    rid = run_id or default_run_id(scenario)
    run_env = {"LICM_RUN_ID": "${LICM_RUN_ID:-%s}" % rid if secure_dir is None else rid}
    hub = f"{'tcp' if secure_dir is None else 'tls'}/world:{port}"
    image = _escape(image)
    owner = "${LICM_UID:-1000}:${LICM_GID:-1000}"

    def role(command: list[str], first: dict[str, Any] | None = None, volumes: tuple[str, ...] = (), **extra: Any) -> dict[str, Any]:
        if secure_dir is not None:  # this service's own credentials, and nothing of the others'
            name = "router" if command[0] == "world" else "supervisor" if command[0] == "supervise" else f"agent-{command[2]}"
            command = [*command, "--secure", SECRETS_DIR]
            volumes = (f"{_escape(_host_path(secure_dir))}/{name}:{SECRETS_DIR}:ro", *volumes)
            extra.setdefault("user", owner)
            env = dict(run_env)
        else:  # the run key (licm_swarm/auth.py), the same file for every role, read-only; 0600, so the owner runs it
            volumes = (f"${{LICM_KEY_FILE:-./run.key}}:{KEY_FILE}:ro", *volumes)
            extra.setdefault("user", owner)
            env = {**run_env, "LICM_KEY_FILE": KEY_FILE}
        service: dict[str, Any] = {"image": image, **(first or {}), "command": command, "environment": env}
        if mounts or volumes:
            service["volumes"] = [*mounts, *volumes]
        service.update(extra)
        return service

    world_up = {"world": {"condition": "service_healthy"}}
    probe = f"import socket; socket.create_connection(('127.0.0.1', {port}), 2).close()"
    services: dict[str, Any] = {
        "world": role(
            ["world", *flags, "--mode", "router", "--listen", f"{hub.partition('/')[0]}/0.0.0.0:{port}"],
            first={"build": "."},
            init=True,
            expose=[str(port)],
            healthcheck={"test": ["CMD", "python", "-c", probe], "interval": "2s", "timeout": "3s", "retries": 30, "start_period": "5s"},
        )
    }
    for i in range(1, scenario.n + 1):
        services[f"agent-{i}"] = role(
            ["agent", "--id", str(i), *flags, "--mode", "client", "--connect", hub],
            first={"pull_policy": "never"},
            init=True,
            depends_on=dict(world_up),
        )
    services["supervisor"] = role(
        ["supervise", *flags, "--mode", "client", "--connect", hub, "--out", f"{RUNS_DIR}/{run_env['LICM_RUN_ID']}"],
        first={"pull_policy": "never"},
        user="${LICM_UID:-1000}:${LICM_GID:-1000}",
        volumes=(f"./runs:{RUNS_DIR}",),
        stop_grace_period=STOP_GRACE,
        depends_on={**world_up, **{f"agent-{i}": {"condition": "service_started"} for i in range(1, scenario.n + 1)}},
    )
    return {"services": services}


def header(scenario: Scenario, generator_args: list[str], run_id: str, secure: bool = False) -> str:
    """The comment on top of the file: how it was made and how to run it."""
    cmd = shlex.join(["licm-swarm", "compose", *generator_args])
    lines = [
        f"{scenario.name}: {scenario.n} agents across containers. Generated by `{cmd}`:",
        "regenerate rather than edit. docs/deploy.md explains the set-up.",
        "",
        "  mkdir -p runs    # else the daemon creates ./runs as root and the supervisor cannot write",
        "  licm-swarm key run.key    # the run key every role reads (once per run; never overwritten)",
        "  LICM_UID=$(id -u) LICM_GID=$(id -g) docker compose up --abort-on-container-exit --exit-code-from supervisor",
        "",
        "runs the scenario to its end and exits with the supervisor's status (0 only if the run",
        "completed; add --build after changing the code).  `world` is the world and the Zenoh router;",
        "each agent-I is one agent process, a Zenoh client of tcp/world; `supervisor` waits for all",
        "their liveliness tokens, starts the run, records it to ./runs/<run id>/ and sends stop, after",
        "which every role exits.  Compose then stops the others: the supervisor runs as PID 1 without",
        "an init, so the SIGTERM it gets while it writes its results does not kill it (stop_grace_period",
        "bounds the wait); during the run SIGTERM/Ctrl-C stops it cleanly with partial results.",
        f"Variables: LICM_RUN_ID (key prefix licm/<id>/ and results directory, default {run_id}),",
        "LICM_UID/LICM_GID (every service's user: the owner of run.key and of the results, default",
        "1000:1000, the image's user), LICM_KEY_FILE (the key file, default ./run.key).",
        "The same flags work with docker-compose 1.29 (`docker-compose up ...`).",
    ]
    if secure:
        lines = [line.replace("tcp/world", "tls/world") for line in lines if "licm-swarm key run.key" not in line]
        at = next(i for i, line in enumerate(lines) if line.startswith("Variables:"))
        lines[at:at + 3] = [f"Secure (TLS, mTLS, user/password, the router's access rules): run id {run_id}, fixed by",
                        "the credentials; each service mounts only its own. LICM_UID/LICM_GID: every service's user,",
                        "the owner of the credentials (`LICM_UID=$(id -u) LICM_GID=$(id -g) docker compose up ...`)."]
    return "".join(f"# {line.replace(chr(10), ' ').replace(chr(13), ' ')}".rstrip() + "\n" for line in lines)


def render(doc: Yaml, head: str = "") -> str:
    """YAML text of ``doc``: block mappings, flow lists of scalars, plain or JSON-quoted scalars."""
    out: list[str] = [head] if head else []
    if not isinstance(doc, dict):
        raise TypeError(f"a YAML document is a mapping, not {type(doc).__name__}")
    _emit_mapping(doc, 0, out)
    return "".join(out)


def _emit_mapping(mapping: dict, indent: int, out: list[str]) -> None:
    pad = " " * indent
    for key, value in mapping.items():
        k = _scalar(str(key), flow=False)
        if isinstance(value, dict) and value:
            out.append(f"{pad}{k}:\n")
            _emit_mapping(value, indent + 2, out)
        elif isinstance(value, list):
            if any(isinstance(v, (dict, list)) for v in value):
                raise TypeError(f"{key}: only lists of scalars are supported")
            out.append(f"{pad}{k}: [{', '.join(_scalar(v, flow=True) for v in value)}]\n")
        elif isinstance(value, dict):
            out.append(f"{pad}{k}: {{}}\n")
        else:
            out.append(f"{pad}{k}: {_scalar(value, flow=False)}\n")


_PLAIN = re.compile(r"[A-Za-z_./][A-Za-z0-9_./:@+-]*|[0-9]+(?:ms|s|m|h)")  # ...or a duration
_RESERVED = {"true", "false", "yes", "no", "on", "off", "null", "y", "n", "~"}


def _scalar(value: Any, flow: bool) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return json.dumps(value)
    text = str(value)
    if not flow and _PLAIN.fullmatch(text) and text.lower() not in _RESERVED and not text.endswith(":"):
        return text
    return json.dumps(text)  # a JSON string is a YAML double-quoted scalar


def compose_yaml(
    scenario: Scenario,
    shape: str | None = None,
    agents: int | None = None,
    config: str | None = None,
    overrides: list[str] | None = None,
    image: str = DEFAULT_IMAGE,
    port: int = DEFAULT_PORT,
    run_id: str | None = None,
    secure_dir: str | None = None,
) -> str:
    """The whole file, header included, for the scenario the flags name."""
    rid = run_id or default_run_id(scenario)
    args: list[str] = []
    if shape is not None:
        args += ["--shape", shape]
    if agents is not None:
        args += ["--agents", str(agents)]
    if config is not None:
        args += ["--config", config]
    for item in overrides or []:
        args += ["--set", item]
    if image != DEFAULT_IMAGE:
        args += ["--image", image]
    if port != DEFAULT_PORT:
        args += ["--port", str(port)]
    if run_id is not None:
        args += ["--run-id", run_id]
    if secure_dir is not None:
        args += ["--secure", secure_dir]
    doc = document(scenario, shape, agents, config, overrides, image, port, run_id, secure_dir)
    return render(doc, header(scenario, args, rid, secure_dir is not None))
