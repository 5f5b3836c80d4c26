"""The pre-imported launcher: starts the run's role processes by forking, not by exec-ing Python.

Starting a role with ``python -m ...`` costs each process its imports (numpy, pydantic, zenoh, the
project: about 0.25 s of CPU and 25 MB of private memory), paid again by every agent; at 100
agents on two cores that alone was 12 s of start-up and most of 6 GB of memory.  The launcher is one
``python -m licm_swarm.launcher`` process that pays the imports once, then forks a child per
request: the child starts with every module already loaded, and shares their pages with the
launcher and its siblings until it writes to them.

Forking is only safe where the process has no other thread: a Zenoh session (its Rust runtime
and network threads) or a BLAS thread pool would leave locks held in the child.  The launcher
never opens a session, starts numpy's BLAS with one thread, and checks before every fork that
it is still single-threaded (:func:`single_threaded`); if not, it refuses the request.

Protocol (one JSON object per line): requests on stdin ``{"name", "module", "argv", "log", "env"}``,
answers on stdout ``{"spawned": name, "pid": P}`` or ``{"refused": name, "why": ...}``, and
``{"exited": P, "code": C}`` when a child ends (C as ``subprocess`` gives it: negative for a
signal).  End of stdin (the supervisor closed it, or died) stops every child still running
(SIGTERM, then SIGKILL) and ends the launcher.
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from licm_swarm.proc import ENV_SUPERVISED, pid_alive

# the role modules whose imports every child shares
ROLE_MODULES = ("licm_swarm.agent.node", "licm_swarm.world.node")
# numpy's BLAS starts a thread pool when it loads (a thread per core), and a process with threads
# must not fork: the launcher's environment limits it to the calling thread.  The roles do no
# linear algebra that a pool would speed up.
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def single_threaded() -> bool:
    """True while this process has exactly one thread (Linux: ``/proc/self/task``)."""
    try:
        return len(os.listdir("/proc/self/task")) == 1
    except OSError:  # not Linux: no /proc; forking there is not supported
        return False


def _run_child(module: str, argv: list[str], log: str, answers: int, wake: tuple[int, int], env: dict[str, str]) -> None:
    """In the forked child: its own output, signals as a fresh process has them, then the role's main."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        for fd in (answers, *wake):
            os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        out = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(out, 1)
        os.dup2(out, 2)
        os.close(out)
        for stream in (sys.stdout, sys.stderr):
            stream.reconfigure(write_through=True)  # type: ignore[union-attr]  # as PYTHONUNBUFFERED would
        os.environ[ENV_SUPERVISED] = str(os.getppid())  # the launcher: it reaps us; we die with it
        os.environ.update(env)  # e.g. the run key, which must not be in argv (the role clears it when it reads it)
        result = importlib.import_module(module).main(argv)
        code = result if isinstance(result, int) else 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _stop_children(children: set[int], on_exit: Callable[[int, int], None], grace: float = 2.0) -> None:
    """SIGTERM every child, then SIGKILL those left after ``grace`` seconds; each one reaped is reported."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in children:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + grace
        while children and time.monotonic() < end:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid:
                children.discard(pid)
                on_exit(pid, status)
            else:
                time.sleep(0.01)
        if not children:
            return


def serve() -> int:
    """The launcher's loop (see the module's docstring)."""
    from licm_swarm.proc import become_supervised_child

    become_supervised_child()  # dies with the supervisor; Ctrl-C is the supervisor's
    for name in ROLE_MODULES:
        importlib.import_module(name)
    gc.collect()
    gc.freeze()  # the imported objects stay out of every child's collections: fewer shared pages copied
    answers = os.dup(1)  # answers go here; the children's fd 1 is their log
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    wake = os.pipe()
    os.set_blocking(wake[1], False)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.set_wakeup_fd(wake[1])
    children: set[int] = set()
    pending = b""

    def answer(msg: dict[str, Any]) -> None:
        try:
            os.write(answers, (json.dumps(msg) + "\n").encode())
        except BrokenPipeError:
            pass  # the supervisor is gone: nobody to tell

    def exited(pid: int, status: int) -> None:
        answer({"exited": pid, "code": os.waitstatus_to_exitcode(status)})

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if not pid:
                return
            children.discard(pid)
            exited(pid, status)

    answer({"ready": os.getpid()})
    try:
        while True:
            ready, _, _ = select.select([0, wake[0]], [], [])
            if wake[0] in ready:
                os.read(wake[0], 4096)
                reap()
            if 0 not in ready:
                continue
            chunk = os.read(0, 65536)
            if not chunk:
                return 0
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                req = json.loads(line)
                if not single_threaded():
                    answer({"refused": req["name"], "why": f"the launcher has {len(os.listdir('/proc/self/task'))} threads"})
                    continue
                pid = os.fork()
                if pid == 0:
                    env = req.get("env") if isinstance(req.get("env"), dict) else {}
                    _run_child(req["module"], list(req["argv"]), req["log"], answers, wake, {str(k): str(v) for k, v in env.items()})
                children.add(pid)
                answer({"spawned": req["name"], "pid": pid})
    finally:
        signal.set_wakeup_fd(-1)
        _stop_children(children, exited)


# ------------------------------------------------------------------------------------------------
# the supervisor's side


class LauncherGone(Exception):
    """The launcher process ended or refused: no more children can be started through it."""


class Launched:
    """A child started by the launcher, with the part of :class:`subprocess.Popen` the supervisor
    uses (``pid``, ``poll``, ``wait``, ``send_signal``, ``returncode``).  Signals go straight to
    the pid; the exit code comes from the launcher, which reaps it."""

    def __init__(self, launcher: Launcher, pid: int) -> None:
        self.launcher = launcher
        self.pid = pid
        self.args = [f"launched pid {pid}"]

    @property
    def returncode(self) -> int | None:
        return self.launcher.codes.get(self.pid)

    def poll(self) -> int | None:
        if self.returncode is None and self.launcher.gone and not pid_alive(self.pid):
            self.launcher.codes.setdefault(self.pid, -signal.SIGKILL)  # ended with the launcher, unreported
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        with self.launcher.cond:
            while self.pid not in self.launcher.codes:
                if self.launcher.gone:
                    # the launcher ended: its children got SIGTERM/SIGKILL from it (or from the kernel)
                    self.launcher.codes.setdefault(self.pid, -signal.SIGKILL)
                    break
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
                self.launcher.cond.wait(left)
            return self.launcher.codes[self.pid]

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass


class Launcher:
    """Starts ``python -m licm_swarm.launcher`` (its imports run while the caller goes on) and
    forks the run's roles through it."""

    def __init__(self, env: dict[str, str] | None = None, start_new_session: bool = False) -> None:
        # the children are forked into the launcher's process group (a test puts it in a group of its own).
        # Ctrl-C reaches the whole foreground group, and the supervisor handles it: the launcher is
        # started with SIGINT ignored (an ignored signal stays ignored across exec), so that not even
        # its first imports, before it ignores SIGINT itself, can be interrupted with a traceback
        in_main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main_thread else None
        try:
            self.popen = subprocess.Popen(
                [sys.executable, "-m", "licm_swarm.launcher"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=None, env={**os.environ, **SINGLE_THREAD_ENV, **(env or {}), ENV_SUPERVISED: str(os.getpid())},
                start_new_session=start_new_session,
            )
        finally:
            if in_main_thread:
                signal.signal(signal.SIGINT, previous)
        self.cond = threading.Condition()
        self.codes: dict[int, int] = {}
        self.answers: dict[str, dict[str, Any]] = {}
        self.gone = False
        self._reader = threading.Thread(target=self._read, name="launcher-answers", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self.cond:
                if "exited" in msg:
                    self.codes[int(msg["exited"])] = int(msg["code"])
                elif "spawned" in msg or "refused" in msg:  # (its first line, "ready", needs no answer)
                    self.answers[str(msg.get("spawned", msg.get("refused")))] = msg
                self.cond.notify_all()
        with self.cond:
            self.gone = True
            self.cond.notify_all()

    def spawn(self, name: str, module: str, argv: list[str], log: Path, timeout: float = 60.0,
              env: dict[str, str] | None = None) -> Launched:
        """Fork ``module.main(argv)`` with its output appended to ``log`` and ``env`` added to its
        environment (through the request pipe: a secret in ``env`` is in no argv); raises
        :class:`LauncherGone`."""
        assert self.popen.stdin is not None
        request = json.dumps({"name": name, "module": module, "argv": argv, "log": str(log), "env": env or {}}) + "\n"
        with self.cond:
            self.answers.pop(name, None)
        try:
            self.popen.stdin.write(request.encode())
            self.popen.stdin.flush()
        except (BrokenPipeError, ValueError):
            raise LauncherGone(f"the launcher ended (exit code {self.popen.poll()})") from None
        end = time.monotonic() + timeout
        with self.cond:
            while name not in self.answers:
                if self.gone:
                    raise LauncherGone(f"the launcher ended (exit code {self.popen.poll()})")
                left = end - time.monotonic()
                if left <= 0:
                    raise LauncherGone(f"the launcher did not start {name} within {timeout:g} s")
                self.cond.wait(left)
            msg = self.answers.pop(name)
        if "refused" in msg:
            raise LauncherGone(f"the launcher refused to fork {name}: {msg.get('why')}")
        return Launched(self, int(msg["pid"]))

    def close(self, timeout: float = 5.0) -> None:
        """End the launcher: it stops any child still running (SIGTERM, then SIGKILL) and exits."""
        if self.popen.stdin is not None and not self.popen.stdin.closed:
            try:
                self.popen.stdin.close()
            except BrokenPipeError:
                pass
        try:
            self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
        self.kill()

    def kill(self) -> None:
        """End the launcher at once if it still runs (SIGKILL: for one that has forked nothing, or
        that did not end when asked) and reap it."""
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait()
        self._reader.join(1.0)


_prestarted: Launcher | None = None


def prestart() -> Launcher:
    """Start the launcher now, for the run this command is about to make: its imports (the role
    modules, 0.4 s and more of CPU) then run on the other core while the command does its own
    (the CLI, the configuration, the supervisor: about as long).  :func:`take` hands it over."""
    global _prestarted
    if _prestarted is None:
        _prestarted = Launcher()
    return _prestarted


def take() -> Launcher:
    """The launcher :func:`prestart` started, or a new one."""
    global _prestarted
    launcher, _prestarted = _prestarted, None
    return launcher if launcher is not None else Launcher()


def discard_prestarted() -> None:
    """A prestarted launcher nobody took (the command ended before its run: bad input, --help,
    Ctrl-C): killed at once - it has forked nothing, and must not outlive the command."""
    global _prestarted
    launcher, _prestarted = _prestarted, None
    if launcher is not None:
        launcher.kill()


if __name__ == "__main__":
    sys.exit(serve())
