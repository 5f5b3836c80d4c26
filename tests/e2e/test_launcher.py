"""The pre-imported launcher forks the run's roles only while it has a single thread, the forked
roles open working Zenoh sessions, and no child outlives the launcher."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from licm_swarm import auth, wire
from licm_swarm.launcher import Launcher
from licm_swarm.proc import kill_process_group, pid_alive, wait_gone
from licm_swarm.scenarios import resolve
from licm_swarm.zsession import Endpoints, free_port, open_session

from .conftest import wait_for


def _threads(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def _thread_names(pid: int) -> list[str]:
    names = []
    for t in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{t}/comm") as f:
            names.append(f.read().strip())
    return names


@pytest.fixture
def launcher():
    la = Launcher(start_new_session=True)
    try:
        yield la
    finally:
        la.close()
        kill_process_group(la.popen)


def test_forked_agents_open_sessions_while_the_launcher_stays_single_threaded(launcher: Launcher, tmp_path: Path) -> None:
    scenario = tmp_path / "scenario.json"
    scenario.write_text(resolve("triangle").model_dump_json())
    port = free_port()
    run_id = "launchertest"
    keys = wire.Keys(run_id)
    key = auth.new_key()
    seen: set[str] = set()
    with open_session(Endpoints("peer", listen=(f"tcp/127.0.0.1:{port}",))) as session:
        sub = session.liveliness().declare_subscriber(keys.alive_agents, lambda s: seen.add(str(s.key_expr)), history=True)
        children = []
        for a in (1, 2):
            argv = ["--scenario", str(scenario), "--run-id", run_id, "--id", str(a), "--mode", "peer",
                    "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"]
            children.append(launcher.spawn(f"agent-{a}", "licm_swarm.agent.node", argv, tmp_path / f"agent-{a}.log",
                                           env={auth.ENV_KEY: key.hex()}))  # the run key, as up hands it over
            # the first child's session is up before the second fork: the launcher still has one thread
            assert wait_for(lambda a=a: keys.alive_agent(a) in seen, 20), (tmp_path / f"agent-{a}.log").read_text()
            assert _threads(launcher.popen.pid) == 1
        for c in children:
            assert int(open(f"/proc/{c.pid}/stat").read().rsplit(")", 1)[1].split()[1]) == launcher.popen.pid  # ppid
            assert _threads(c.pid) > 1  # the child's own Zenoh runtime
            # agent/node.py tune_process: every Zenoh runtime handed over to one worker ("app"), and
            # SCHED_BATCH for every thread of the agent (set before the first one started)
            names = _thread_names(c.pid)
            assert not any(name.startswith(("rx-", "tx-", "acc-", "net-")) for name in names), names
            assert any(name.startswith("app-") for name in names), names
            assert {os.sched_getscheduler(int(t)) for t in os.listdir(f"/proc/{c.pid}/task")} == {os.SCHED_BATCH}
        assert os.sched_getscheduler(launcher.popen.pid) == os.SCHED_OTHER  # the launcher itself is not changed
        children[0].send_signal(signal.SIGTERM)
        assert children[0].wait(10) == 0  # the agent's own SIGTERM handling: a clean stop, reaped by the launcher
        # the key came through the request pipe: in no argv, and the role cleared it from its environment
        for c in children[1:]:
            assert key.hex().encode() not in open(f"/proc/{c.pid}/cmdline", "rb").read()
            assert key.hex().encode() not in open(f"/proc/{c.pid}/environ", "rb").read()
        sub.undeclare()
    # closing the launcher stops the child still running
    launcher.close()
    assert wait_gone(children[1].pid, 10)
    assert children[1].poll() is not None


def test_a_role_that_fails_reports_its_exit_code(launcher: Launcher, tmp_path: Path) -> None:
    child = launcher.spawn("agent-x", "licm_swarm.agent.node", ["--scenario", str(tmp_path / "missing.json"), "--run-id", "r",
                                                                "--id", "1"], tmp_path / "x.log")
    assert child.wait(20) == 2  # a missing scenario file: bad input
    assert "missing.json" in (tmp_path / "x.log").read_text()


def test_the_launcher_refuses_to_fork_with_a_thread_running(tmp_path: Path) -> None:
    # without the single-thread setting numpy's BLAS starts a pool when the role modules load
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = "2"
    p = subprocess.Popen([sys.executable, "-m", "licm_swarm.launcher"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         env=env, start_new_session=True)
    try:
        assert p.stdout is not None and p.stdin is not None
        assert "ready" in json.loads(p.stdout.readline())
        if _threads(p.pid) == 1:
            pytest.skip("this numpy starts no BLAS thread at import: nothing to refuse")
        p.stdin.write(json.dumps({"name": "a", "module": "licm_swarm.agent.node", "argv": ["--help"],
                                  "log": str(tmp_path / "a.log")}).encode() + b"\n")
        p.stdin.flush()
        answer = json.loads(p.stdout.readline())
        assert answer.get("refused") == "a" and "threads" in answer["why"]
        assert not (tmp_path / "a.log").exists()
    finally:
        kill_process_group(p)
    assert not pid_alive(p.pid)


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def _command(tmp_path: Path, prelude: str, argv: list[str], **popen: Any) -> subprocess.Popen:
    """``licm-swarm ARGV`` through its entry point (``licm_swarm/entry.py``) in a process group of its
    own, after ``prelude``: Python that wraps what the test watches."""
    script = tmp_path / "command.py"
    script.write_text(f"import sys\nfrom licm_swarm import entry\n{prelude}sys.argv = {['licm-swarm', *argv]!r}\nentry.main()\n")
    return subprocess.Popen([sys.executable, str(script)], text=True, start_new_session=True, **popen)


def test_the_command_prestarts_the_launcher_for_up_and_takes_it_for_the_run(tmp_path: Path) -> None:
    # the licm-swarm command (licm_swarm/entry.py) starts the launcher before its own imports; the run
    # forks its roles through that very process (processes.json names it), and nothing is left after
    out = tmp_path / "run"
    prelude = (
        "from licm_swarm import launcher\n"
        "real = launcher.take\n"
        "def take():\n"
        "    la = real()\n"
        "    print('taken', la.popen.pid, flush=True)\n"
        "    return la\n"
        "launcher.take = take\n"
        "early = launcher.prestart\n"
        "def prestart():\n"
        "    la = early()\n"
        "    print('prestarted', la.popen.pid, 'cli imported' if 'licm_swarm.cli' in sys.modules else 'before the cli', flush=True)\n"
        "    return la\n"
        "launcher.prestart = prestart\n")
    proc = _command(tmp_path, prelude, ["up", "--shape", "triangle", "--set", "stop.k_max=5", "--quiet", "--no-plots", "--out", str(out)],
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        output, _ = proc.communicate(timeout=120)
    finally:
        kill_process_group(proc)
    assert proc.returncode == 1, output  # k_max before arrival: completed, not arrived
    taken = [int(line.split()[1]) for line in output.splitlines() if line.startswith("taken ")]
    prestarted = [line.split(maxsplit=2)[1:] for line in output.splitlines() if line.startswith("prestarted ")]
    processes = json.loads((out / "processes.json").read_text())
    assert taken == [processes["launcher"]], output
    assert prestarted == [[str(processes["launcher"]), "before the cli"]], output
    assert wait_for(lambda: _group_gone(proc.pid), 10.0)


@pytest.mark.parametrize("argv", [["up", "--shape", "nonexistent"], ["up", "--set", "stop.k_max=x"]])
def test_a_prestarted_launcher_never_outlives_a_command_that_fails_before_its_run(argv: list[str], tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "licm_swarm", *argv, "--out", str(tmp_path / "run")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        # the launcher was started (the command began as a run) and is gone with the command, at once
        assert _group_gone(proc.pid), "a process of the command's group is still running"
    finally:
        kill_process_group(proc)


def test_only_up_prestarts() -> None:
    from licm_swarm.entry import starts_a_run

    assert starts_a_run(["up", "--shape", "triangle"]) and starts_a_run(["up"])
    assert not starts_a_run(["up", "--help"]) and not starts_a_run(["up", "-h", "--shape", "x"])
    assert not starts_a_run(["sim", "--shape", "triangle"]) and not starts_a_run([]) and not starts_a_run(["supervise"])


def test_ctrl_c_before_the_run_is_one_line_exit_130_and_leaves_nothing(tmp_path: Path) -> None:
    # a Ctrl-C while `up` still reads its scenario (the launcher prestarted, no supervisor yet):
    # typer makes such an interrupt exit 130 without a word; the CLI says it in one line
    prelude = (
        "import os, signal\n"
        "from licm_swarm import cli\n"
        "real = cli._scenario_with_faults\n"
        "def interrupted(*args, **kwargs):\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    return real(*args, **kwargs)\n"
        "cli._scenario_with_faults = interrupted\n")
    proc = _command(tmp_path, prelude, ["up", "--shape", "triangle", "--out", str(tmp_path / "run")],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, (out, err)
        assert err.strip() == "licm-swarm: interrupted" and not out.strip(), (out, err)
        assert _group_gone(proc.pid) and not (tmp_path / "run").exists()
    finally:
        kill_process_group(proc)


def test_the_launcher_ignores_ctrl_c_from_its_first_instruction() -> None:
    # Ctrl-C goes to the whole foreground group; the launcher is started with SIGINT ignored, so it is
    # ignored before any of its own code runs (read right after the start, before its imports are done)
    before = signal.getsignal(signal.SIGINT)
    la = Launcher(start_new_session=True)
    try:
        with open(f"/proc/{la.popen.pid}/status") as f:
            ignored = int(next(line for line in f if line.startswith("SigIgn:")).split()[1], 16)
        assert ignored & (1 << (signal.SIGINT - 1)), f"SigIgn {ignored:x}"
        assert signal.getsignal(signal.SIGINT) is before  # the caller's own handler is back
    finally:
        la.close()
        kill_process_group(la.popen)
