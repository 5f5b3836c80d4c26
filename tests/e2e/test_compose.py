"""docker-compose.yml and the Dockerfile, checked without a Docker engine.

- the committed docker-compose.yml is exactly what ``licm-swarm compose --shape triangle`` prints;
- a real compose implementation (Debian's ``docker-compose``) parses and validates the committed
  file and generated ones, and reads back the structure the generator meant;
- the services' commands, run as plain processes on loopback in compose's order (world healthy,
  then agents, then the supervisor as PID 1 of its own PID namespace, as in a container), finish
  the run, and compose's ``--abort-on-container-exit`` SIGTERM does not cost the results;
- the Dockerfile's install (its build context per .dockerignore, ``pip install <context>``, not
  editable) works in a fresh venv, and the image's health check and entry point run from it.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from licm_swarm import auth
from licm_swarm.scenarios import resolve
from licm_swarm.supervisor import compose
from licm_swarm.zsession import free_port
from tests.e2e.conftest import wait_for

REPO = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "licm_swarm.cli"]


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LICM_")}
    return {**env, **extra}


def generate(*args: str) -> str:
    res = subprocess.run([*CLI, "compose", *args], capture_output=True, text=True, env=clean_env(), cwd=REPO, timeout=60)
    assert res.returncode == 0, res.stderr
    return res.stdout


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR:-default}`` (the only form the generator writes) and ``$$``."""
    text = re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m[1]) or m[2], text)
    return text.replace("$$", "$")


# -- the generator --------------------------------------------------------------------------------

def test_committed_compose_file_is_what_the_generator_prints():
    committed = (REPO / "docker-compose.yml").read_text()
    assert committed == generate("--shape", "triangle"), "regenerate: licm-swarm compose --shape triangle > docker-compose.yml"
    assert "docker compose up --abort-on-container-exit --exit-code-from supervisor" in committed


def test_generator_one_service_per_agent_same_scenario_everywhere():
    doc = compose.document(resolve("hexagon"), shape="hexagon")
    services = doc["services"]
    assert list(services) == ["world", *[f"agent-{i}" for i in range(1, 7)], "supervisor"]
    world = services["world"]
    assert world["command"] == ["world", "--shape", "hexagon", "--mode", "router", "--listen", "tcp/0.0.0.0:7447"]
    assert world["build"] == "." and "healthcheck" in world
    for i in range(1, 7):
        s = services[f"agent-{i}"]
        assert s["command"] == ["agent", "--id", str(i), "--shape", "hexagon", "--mode", "client", "--connect", "tcp/world:7447"]
        assert s["depends_on"] == {"world": {"condition": "service_healthy"}} and s["image"] == world["image"]
    sup = services["supervisor"]
    assert sup["command"][:7] == ["supervise", "--shape", "hexagon", "--mode", "client", "--connect", "tcp/world:7447"]
    key = "${LICM_KEY_FILE:-./run.key}:/run/secrets/licm-run.key:ro"  # the run key, the same file for every role
    assert sup["command"][7:] == ["--out", "/runs/${LICM_RUN_ID:-hexagon}"] and sup["volumes"] == [key, "./runs:/runs"]
    assert all(s["environment"] == {"LICM_RUN_ID": "${LICM_RUN_ID:-hexagon}", "LICM_KEY_FILE": "/run/secrets/licm-run.key"}
               and key in s["volumes"] and s["user"] == "${LICM_UID:-1000}:${LICM_GID:-1000}" for s in services.values())

    # a config file is mounted into every container; overrides reach every role; $ is escaped
    scenario = resolve(config=REPO / "configs/examples/trap.toml", overrides=["stop.k_max=500"])
    doc = compose.document(scenario, config="configs/examples/trap.toml", overrides=["stop.k_max=500", "name=a$b"])
    for s in doc["services"].values():
        assert "--config" in s["command"] and s["command"][s["command"].index("--config") + 1] == "/etc/licm-swarm/trap.toml"
        assert "./configs/examples/trap.toml:/etc/licm-swarm/trap.toml:ro" in s["volumes"]
        assert ["--set", "stop.k_max=500"] == s["command"][s["command"].index("--set"):][:2] and "name=a$$b" in s["command"]
    assert len(doc["services"]) == scenario.n + 2


def test_compose_command_errors_are_one_line():
    res = subprocess.run([*CLI, "compose", "--shape", "nonagon"], capture_output=True, text=True, env=clean_env(), timeout=60)
    assert res.returncode == 2 and res.stdout == "" and res.stderr.count("\n") == 1, res.stderr
    res = subprocess.run([*CLI, "compose", "--run-id", "a/b"], capture_output=True, text=True, env=clean_env(), timeout=60)
    assert res.returncode == 2 and "run id" in res.stderr


# -- a real compose implementation ---------------------------------------------------------------

DOCKER_COMPOSE = shutil.which("docker-compose")
needs_compose = pytest.mark.skipif(
    DOCKER_COMPOSE is None, reason="docker-compose not installed (CI: apt-get install -y --no-install-recommends docker-compose)"
)


def yaml_to_data(text: str):
    """Parse YAML with the interpreter docker-compose runs on (it ships PyYAML)."""
    first = Path(DOCKER_COMPOSE).read_bytes()[:200].split(b"\n", 1)[0].decode(errors="replace")
    assert first.startswith("#!") and "python" in first, f"not the Python docker-compose: {first}"
    interp = first[2:].strip().split()
    res = subprocess.run([*interp, "-c", "import json, sys, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"],
                         input=text, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def compose_config(path: Path, env: dict[str, str]):
    """``docker-compose -f path config``: validation and the file as compose understood it."""
    cmd = [DOCKER_COMPOSE, "-f", str(path), "--project-directory", str(REPO)]
    res = subprocess.run([*cmd, "config", "-q"], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    res = subprocess.run([*cmd, "config"], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    return yaml_to_data(res.stdout)


@needs_compose
@pytest.mark.parametrize("variant", ["committed-triangle", "hexagon", "trap-config"])
def test_docker_compose_validates_and_reads_back_the_files(tmp_path, variant):
    if variant == "committed-triangle":
        path, scenario, kwargs = REPO / "docker-compose.yml", resolve("triangle"), {"shape": "triangle"}
    elif variant == "hexagon":
        path, scenario, kwargs = tmp_path / "docker-compose.hexagon.yml", resolve("hexagon"), {"shape": "hexagon"}
        path.write_text(generate("--shape", "hexagon"))
    else:
        kwargs = {"config": "configs/examples/trap.toml", "overrides": ["stop.k_max=500"]}
        scenario = resolve(config=REPO / kwargs["config"], overrides=kwargs["overrides"])
        path = tmp_path / "docker-compose.trap.yml"
        path.write_text(generate("--config", kwargs["config"], "--set", "stop.k_max=500"))
    text = path.read_text()
    expected = compose.document(scenario, **kwargs)
    # the tiny emitter writes YAML that a real parser reads as exactly the intended document
    raw = yaml_to_data(text)
    assert raw == expected

    for run_id in (None, f"rid-{secrets.token_hex(2)}"):
        env = clean_env(**({"LICM_RUN_ID": run_id} if run_id else {}))
        cfg = compose_config(path, env)
        rid = run_id or compose.default_run_id(scenario)
        services = cfg["services"]
        assert set(services) == set(expected["services"])
        for name, want in expected["services"].items():
            got = services[name]
            assert got["command"] == [interpolate(a, env) for a in want["command"]], name
            assert got["environment"] == {"LICM_RUN_ID": rid, "LICM_KEY_FILE": "/run/secrets/licm-run.key"}
            assert got["image"] == "licm-swarm:latest"
            assert got.get("depends_on", {}) == want.get("depends_on", {})
        assert services["supervisor"]["command"][-2:] == ["--out", f"/runs/{rid}"]
        assert f"{REPO}/runs:/runs" in services["supervisor"]["volumes"][-1]
        assert services["world"]["build"]["context"] == str(REPO)
        assert services["world"]["healthcheck"]["test"][:3] == ["CMD", "python", "-c"]
        assert all(services[f"agent-{i}"]["depends_on"]["world"]["condition"] == "service_healthy" for i in range(1, scenario.n + 1))
        if variant == "trap-config":
            assert all(f"{REPO}/configs/examples/trap.toml:/etc/licm-swarm/trap.toml:ro" in s["volumes"] for s in services.values())


# -- the services' commands, run the way compose runs them -----------------------------------------

def _can_unshare_pid() -> str | None:
    if shutil.which("unshare") is None:
        return "needs util-linux's unshare (apt-get install -y util-linux)"
    res = subprocess.run(["unshare", "--pid", "--fork", "true"], capture_output=True, text=True, timeout=20)
    return None if res.returncode == 0 else f"cannot make a PID namespace here: {res.stderr.strip()}"


def _children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def test_compose_services_run_the_triangle_and_survive_compose_abort(tmp_path):
    """`up --abort-on-container-exit --exit-code-from supervisor`, emulated on loopback.

    compose starts the world, waits for its health check, starts the agents and the supervisor
    (PID 1 of its container); when the first container exits it SIGTERMs the rest and waits up to
    stop_grace_period.  The supervisor must still write complete results and exit 0.
    """
    why = _can_unshare_pid()
    if why:
        pytest.skip(why)
    port = free_port()
    doc = compose.document(resolve("triangle"), shape="triangle", port=port)
    run_id = f"ct-{secrets.token_hex(3)}"
    env = clean_env(LICM_RUN_ID=run_id, PYTHONUNBUFFERED="1")
    runs = tmp_path / "runs"
    runs.mkdir()
    key_file = tmp_path / "run.key"  # licm-swarm key run.key, as the file's header says
    auth.write_key_file(key_file)

    def argv(service: dict) -> list[str]:
        out = []
        for a in service["command"]:
            a = interpolate(a, env).replace("tcp/world:", "tcp/127.0.0.1:").replace("tcp/0.0.0.0:", "tcp/127.0.0.1:")
            out.append(str(runs) + a[len("/runs"):] if a.startswith("/runs/") else a)
        return [sys.executable, "-m", "licm_swarm.cli", *out]

    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, cmd: list[str]) -> None:
        service_env = {**env, **{k: interpolate(v, env) for k, v in doc["services"][name]["environment"].items()}}
        if service_env.get("LICM_KEY_FILE") == compose.KEY_FILE:  # the service's read-only mount of ./run.key
            assert f"${{LICM_KEY_FILE:-./run.key}}:{compose.KEY_FILE}:ro" in doc["services"][name]["volumes"]
            service_env["LICM_KEY_FILE"] = str(key_file)
        with open(tmp_path / f"{name}.log", "wb") as log:
            procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                           env=service_env, cwd=tmp_path, start_new_session=True)

    def log(name: str) -> str:
        return (tmp_path / f"{name}.log").read_text(errors="replace")

    try:
        services = doc["services"]
        start("world", argv(services["world"]))
        health = services["world"]["healthcheck"]["test"]
        assert health[:2] == ["CMD", "python"]
        probe = [sys.executable, *health[2:]]
        assert wait_for(lambda: subprocess.run(probe, capture_output=True).returncode == 0, timeout=30, interval=0.2), log("world")
        agents = [name for name in services if name.startswith("agent-")]
        for name in agents:
            start(name, argv(services[name]))
        start("supervisor", ["unshare", "--pid", "--fork", *argv(services["supervisor"])])
        sup = procs["supervisor"]
        pid1 = wait_for(lambda: _children(sup.pid), timeout=10)
        assert pid1, "the supervisor's PID-1 process did not appear"
        pid1 = pid1[0]

        # compose: the first container to exit stops all the others
        first = wait_for(lambda: next((n for n, p in procs.items() if p.poll() is not None), None), timeout=60, interval=0.01)
        assert first is not None, "nothing finished within 60 s"
        assert first != "supervisor", "the supervisor exited before every role: " + log("supervisor")
        sigterm_sent = time.monotonic()
        for name, p in procs.items():
            if p.poll() is None:
                os.kill(pid1 if name == "supervisor" else p.pid, signal.SIGTERM)
        supervisor_was_running = sup.poll() is None
        try:
            code = sup.wait(timeout=60)  # stop_grace_period
        except subprocess.TimeoutExpired:
            pytest.fail("the supervisor outlived stop_grace_period: " + log("supervisor"))
        finish_s = time.monotonic() - sigterm_sent
    finally:
        for p in procs.values():
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10)

    assert supervisor_was_running, "the emulation must SIGTERM a supervisor that is still writing"
    assert code == 0, log("supervisor")
    out = runs / run_id
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] and m["arrived"] and m["run_id"] == run_id
    assert sorted(p.name for p in out.glob("*.png")), "the figures were cut short"
    print(f"compose emulation: first exit {first}, supervisor finished {finish_s:.2f} s after SIGTERM, ticks {m['ticks']}")


# -- the Dockerfile's install, without an engine ---------------------------------------------------

def dockerignore_patterns() -> list[str]:
    lines = [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()]
    patterns = [line for line in lines if line and not line.startswith("#")]
    assert not any(p.startswith("!") for p in patterns), "exceptions are not emulated here"
    return [p.strip("/") for p in patterns]


def ignored(rel: str, patterns: list[str]) -> bool:
    """Docker's rule: a pattern matches a path or one of its parent directories; `*` stays in one level."""
    parts = rel.split("/")
    for pattern in patterns:
        pat = pattern.split("/")
        if pat[0] == "**":
            pat = pat[1:]
            spans = [parts[i:i + len(pat)] for i in range(len(parts) - len(pat) + 1)]
        else:
            spans = [parts[:len(pat)]] if len(parts) >= len(pat) else []
        if any(len(s) == len(pat) and all(fnmatch.fnmatchcase(a, b) for a, b in zip(s, pat)) for s in spans):
            return True
    return False


def build_context(dest: Path) -> list[str]:
    patterns = dockerignore_patterns()
    copied = []
    for root, dirs, files in os.walk(REPO):
        rel_root = Path(root).relative_to(REPO).as_posix()
        rel_root = "" if rel_root == "." else rel_root + "/"
        dirs[:] = [d for d in dirs if not ignored(rel_root + d, patterns)]
        for f in files:
            rel = rel_root + f
            if not ignored(rel, patterns):
                (dest / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(REPO / rel, dest / rel)
                copied.append(rel)
    return copied


def test_dockerfile_install_steps_in_a_fresh_venv(tmp_path):
    # the instructions, continuation lines joined, comments dropped
    dockerfile = "\n".join(line for line in re.sub(r"\\\n\s*", " ", (REPO / "Dockerfile").read_text()).splitlines()
                           if line.strip() and not line.lstrip().startswith("#"))
    assert re.search(r"^FROM python:3\.11-slim", dockerfile, re.M)
    copy = re.search(r"^COPY \. (\S+)$", dockerfile, re.M)
    assert copy, "the Dockerfile copies the build context"
    src = copy[1]
    assert re.search(rf"^RUN pip install {re.escape(src)}(\s|$)", dockerfile, re.M) and "pip install -e" not in dockerfile
    assert re.search(r"^USER (?!root)\S+", dockerfile, re.M), "the image runs as a non-root user"
    health = json.loads(re.search(r"^HEALTHCHECK .*?CMD (\[.*\])$", dockerfile, re.M)[1])
    entry = json.loads(re.search(r"^ENTRYPOINT (\[.*\])$", dockerfile, re.M)[1])
    assert entry == ["licm-swarm"]

    ctx = tmp_path / "context"
    copied = build_context(ctx)
    assert "pyproject.toml" in copied and "configs/triangle.toml" in copied and "supervisor/compose.py" in copied
    assert not any(p.startswith((".venv/", ".git/", "runs/", "tests/")) or "__pycache__" in p for p in copied)

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    t0 = time.monotonic()
    # --no-compile: byte-compiling every dependency was half of this test's minute (the image compiles them;
    # what is checked here is that the install resolves and the commands run)
    res = subprocess.run([str(venv / "bin/pip"), "install", "--quiet", "--no-compile", str(ctx)], capture_output=True, text=True,
                         timeout=600, env=clean_env(PIP_DISABLE_PIP_VERSION_CHECK="1"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    install_s = time.monotonic() - t0
    bin_ = venv / "bin"

    def run(args: list[str], cwd: Path = tmp_path) -> subprocess.CompletedProcess:
        return subprocess.run(args, capture_output=True, text=True, cwd=cwd, timeout=120, env=clean_env())

    where = run([str(bin_ / "python"), "-c", "import licm_swarm.supervisor.compose as c; print(c.__file__)"])
    assert where.returncode == 0 and where.stdout.strip().startswith(str(venv)), where.stdout + where.stderr
    helped = run([str(bin_ / entry[0]), "--help"])
    assert helped.returncode == 0 and all(c in helped.stdout for c in ("world", "agent", "supervise", "router", "compose"))
    checked = run([str(bin_ / entry[0]), "validate", "configs/triangle.toml"], cwd=REPO)
    assert checked.returncode == 0 and json.loads(checked.stdout)["name"] == "triangle", checked.stderr
    assert health[0] == "python"
    healthy = run([str(bin_ / "python"), *health[1:]])
    assert healthy.returncode == 0, healthy.stderr
    composed = run([str(bin_ / entry[0]), "compose", "--shape", "triangle"])
    assert composed.returncode == 0 and composed.stdout == (REPO / "docker-compose.yml").read_text()
    print(f"Dockerfile install into a fresh venv: {install_s:.1f} s")
