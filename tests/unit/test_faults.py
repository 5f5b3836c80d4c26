"""Fault injection: the ``[[faults]]`` schedule's validation, the ``up`` flag shorthands
(supervisor/faults.py ``cli_faults``), and the process faults (crash = SIGKILL, freeze =
SIGSTOP/SIGCONT) carried out with fake process operations that record every call."""

from __future__ import annotations

import signal
import time

import pytest

from licm_swarm.config import ConfigError, FaultConfig, validate
from licm_swarm.scenarios import paper_scenario_data
from licm_swarm.supervisor.faults import ProcessFaults, cli_faults, parse_freeze, parse_kill, parse_window

KILL, STOP, CONT = signal.SIGKILL, signal.SIGSTOP, signal.SIGCONT


# ------------------------------------------------------------------------------------------
# the schedule in a scenario: validation, one-line errors


def with_faults(*faults: dict, shape: str = "triangle") -> dict:
    data = paper_scenario_data(shape)
    data["faults"] = list(faults)
    return data


def test_a_good_schedule_validates():
    s = validate(with_faults(
        {"kind": "delay", "ticks": 2, "links": [[1, 2]], "start": 5, "end": 9},
        {"kind": "loss", "p": 0.3},
        {"kind": "burst", "start": 10},
        {"kind": "partition", "agents": [3], "start": 1, "end": 4},
        {"kind": "crash", "target": "leader", "start": 100, "restart_after": 20},
        {"kind": "freeze", "target": "2", "start": 50, "duration_s": 1.5},
    ))
    assert [f.kind for f in s.faults] == ["delay", "loss", "burst", "partition", "crash", "freeze"]
    assert s.faults[0].links == [(1, 2)] and s.faults[0].end == 9
    assert s.faults[1].end is None and s.faults[1].start == 0  # default: the whole run
    assert s.faults[4].target == "leader"


@pytest.mark.parametrize(
    "fault, needles",
    [
        ({"kind": "loss", "p": 0.5, "start": 10, "end": 10}, ["faults.0", "end (10) must be after start (10)"]),
        ({"kind": "delay", "ticks": 1, "start": 10, "end": 3}, ["faults.0", "end (3) must be after start (10)"]),
        ({"kind": "crash", "start": 10}, ["faults.0", "crash needs target"]),
        ({"kind": "freeze", "start": 10, "duration_s": 1.0}, ["faults.0", "freeze needs target"]),
        ({"kind": "crash", "target": "boss"}, ["faults.0", "boss"]),
        ({"kind": "crash", "target": "7"}, ["faults", "[7]", "not in 1..3"]),
        ({"kind": "crash", "target": "0"}, ["faults", "[0]", "not in 1..3"]),
        ({"kind": "freeze", "target": "2", "start": 3}, ["faults.0", "duration_s", "end"]),
        ({"kind": "partition", "start": 1, "end": 5}, ["faults.0", "partition needs agents"]),
        ({"kind": "partition", "agents": [1, 4]}, ["faults", "[4]", "not in 1..3"]),
        ({"kind": "delay", "links": [[1, 9]]}, ["faults", "[9]", "not in 1..3"]),
        ({"kind": "explode"}, ["faults.0.kind"]),
        ({"kind": "loss", "p": 1.5}, ["faults.0.p"]),
        ({"kind": "loss", "p": 0.1, "colour": "red"}, ["faults.0.colour", "unknown key"]),
    ],
)
def test_bad_faults_give_one_line_errors(fault, needles):
    with pytest.raises(ConfigError) as exc:
        validate(with_faults(fault), "x.toml")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("x.toml: ")
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_fault_in_the_second_table_is_named_by_its_index():
    with pytest.raises(ConfigError, match=r"faults\.1: crash needs target"):
        validate(with_faults({"kind": "loss", "p": 0.1}, {"kind": "crash", "start": 3}))


# ------------------------------------------------------------------------------------------
# CLI shorthands


def flags(**kw) -> list[dict]:
    args = dict(delay=None, jitter=0, loss=None, burst=None, kills=[], freezes=[], partitions=[], restart_after=None)
    args.update(kw)
    return cli_faults(**args)


def test_no_flags_no_faults():
    assert flags() == []


def test_parse_window_forms():
    assert parse_window("--loss", "0.3") == (0.3, 0, None)
    assert parse_window("--loss", "0.3@10") == (0.3, 10, None)
    assert parse_window("--loss", " 0.3@10:20 ") == (0.3, 10, 20)
    assert parse_window("--delay", "4") == (4.0, 0, None)


@pytest.mark.parametrize("text", ["", "x", "@10", "0.3@", "0.3@10:", "-1", "0.3@-2", "0.3@1:2:3"])
def test_parse_window_rejects_with_the_flag_name(text):
    with pytest.raises(ConfigError, match="--loss"):
        parse_window("--loss", text)


def test_parse_kill_and_freeze():
    f = parse_kill("2@300", 40)
    assert (f.kind, f.target, f.start, f.restart_after) == ("crash", "2", 300, 40)
    f = parse_kill("leader@400", None)
    assert (f.kind, f.target, f.start, f.restart_after) == ("crash", "leader", 400, None)
    f = parse_freeze("3@100:2s")
    assert (f.kind, f.target, f.start, f.duration_s, f.end) == ("freeze", "3", 100, 2.0, None)
    assert parse_freeze("leader@7:0.25s").duration_s == 0.25


@pytest.mark.parametrize("text", ["2", "2@", "@3", "two@3", "2@-1", "2@3.5", "leader", "2@3:1s"])
def test_parse_kill_rejects_with_the_flag_name(text):
    with pytest.raises(ConfigError, match="--kill"):
        parse_kill(text, None)


@pytest.mark.parametrize("text", ["3@100", "3@100:2", "3@100:s", "3:2s", "x@1:2s", "3@100:-1s"])
def test_parse_freeze_rejects_with_the_flag_name(text):
    with pytest.raises(ConfigError, match="--freeze"):
        parse_freeze(text)


def test_cli_faults_every_flag():
    out = flags(delay="3@100:200", jitter=2, loss="0.1@50", burst="0.2@10:90", kills=["2@300", "leader@400"],
                freezes=["1@20:0.5s"], partitions=["1,2@100:200", "3"], restart_after=25)
    kinds = [f["kind"] for f in out]
    assert kinds == ["delay", "loss", "burst", "partition", "partition", "crash", "crash", "freeze"]
    delay, loss, burst, part, part_all, kill, kill_leader, freeze = out
    assert (delay["ticks"], delay["jitter"], delay["start"], delay["end"]) == (3, 2, 100, 200)
    assert (loss["p"], loss["start"], loss["end"]) == (0.1, 50, None)
    assert (burst["start"], burst["end"], burst["loss_good"], burst["loss_bad"]) == (10, 90, 0.0, 1.0)
    # stationary share of the bad state = the mean loss rate asked for
    assert burst["p_good_bad"] / (burst["p_good_bad"] + burst["p_bad_good"]) == pytest.approx(0.2, rel=1e-12)
    assert (part["agents"], part["start"], part["end"]) == ([1, 2], 100, 200)
    assert (part_all["agents"], part_all["start"], part_all["end"]) == ([3], 0, None)
    assert (kill["target"], kill["start"], kill["restart_after"]) == ("2", 300, 25)
    assert (kill_leader["target"], kill_leader["start"]) == ("leader", 400)
    assert (freeze["target"], freeze["start"], freeze["duration_s"]) == ("1", 20, 0.5)
    # plain JSON-able dicts that the scenario accepts as its [[faults]]
    s = validate(with_faults(*out))
    assert [f.kind for f in s.faults] == kinds
    assert s.faults[0] == FaultConfig(**delay)


def test_jitter_alone_makes_a_delay_fault():
    (f,) = flags(jitter=3)
    assert (f["kind"], f["ticks"], f["jitter"]) == ("delay", 0, 3)


@pytest.mark.parametrize("p", [0.05, 0.5, 0.75])
def test_burst_mean_rate(p):
    (f,) = flags(burst=str(p))
    assert f["p_good_bad"] / (f["p_good_bad"] + f["p_bad_good"]) == pytest.approx(p, rel=1e-9)


@pytest.mark.parametrize(
    "kw, flag",
    [
        (dict(delay="2.5"), "--delay"),
        (dict(delay="soon"), "--delay"),
        (dict(loss="1.5"), "--loss"),
        (dict(loss="lots"), "--loss"),
        (dict(burst="0"), "--burst"),
        (dict(burst="1"), "--burst"),
        (dict(burst="x@3"), "--burst"),
        (dict(partitions=["a,b@1:2"]), "--partition"),
        (dict(partitions=["1,2@x"]), "--partition"),
        (dict(partitions=["1,2@200:100"]), "--partition"),
        (dict(kills=["2@x"]), "--kill"),
        (dict(freezes=["2@5"]), "--freeze"),
    ],
)
def test_cli_faults_bad_text_is_a_config_error_naming_the_flag(kw, flag):
    with pytest.raises(ConfigError) as exc:
        flags(**kw)
    assert flag in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "kw, flag",
    [
        # windows that end before they start: as for --partition, a one-line error naming the flag
        (dict(delay="5@100:50"), "--delay"),
        (dict(loss="0.1@10:10"), "--loss"),
        (dict(burst="0.2@30:20"), "--burst"),
        # a freeze of zero seconds matches the pattern but is not a freeze
        (dict(freezes=["3@100:0s"]), "--freeze"),
    ],
)
def test_cli_faults_window_and_duration_errors_are_config_errors(kw, flag):
    # The CLI (licm_swarm/cli.py `up`) only catches ConfigError around cli_faults; anything else
    # is a traceback.  These inputs pass the shorthand's regex and then fail FaultConfig.
    with pytest.raises(ConfigError) as exc:
        flags(**kw)
    assert flag in str(exc.value)


@pytest.mark.parametrize("p", [0.8, 0.9, 0.99])
def test_high_burst_rates_inside_zero_one_are_accepted_or_refused_cleanly(p):
    # `--burst P` promises P in (0, 1); with p_bad_good = 0.25, p_good_bad = P/4/(1-P) exceeds 1
    # for P > 0.8 (and, by rounding, already at 0.8).  Either the fault has the asked-for mean or a
    # ConfigError says why not.
    try:
        (f,) = flags(burst=str(p))
    except ConfigError as exc:
        assert "--burst" in str(exc)
        return
    fault = FaultConfig(**f)
    assert fault.p_good_bad / (fault.p_good_bad + fault.p_bad_good) == pytest.approx(p, rel=1e-9)


# ------------------------------------------------------------------------------------------
# ProcessFaults with fake process operations


class FakeProcs:
    """Records every signal / restart / log call together with the tick it happened at."""

    def __init__(self) -> None:
        self.tick: int | None = None
        self.signals: list[tuple[int | None, int, int]] = []  # (tick, agent, signal)
        self.restarts: list[tuple[int | None, int]] = []
        self.logs: list[tuple[str, int, dict]] = []
        self.stopped: set[int] = set()

    def signal_agent(self, agent: int, sig: int) -> bool:
        self.signals.append((self.tick, agent, sig))
        if sig == STOP:
            self.stopped.add(agent)
        elif sig == CONT:
            self.stopped.discard(agent)
        return True

    def restart_agent(self, agent: int) -> None:
        self.restarts.append((self.tick, agent))

    def log(self, kind: str, tick: int, **fields) -> None:
        self.logs.append((kind, tick, fields))

    def faults(self, *faults: FaultConfig) -> ProcessFaults:
        return ProcessFaults(list(faults), self.signal_agent, self.restart_agent, self.log)

    def run(self, pf: ProcessFaults, ticks, leader=lambda t: 3) -> None:
        for t in ticks:
            self.tick = t
            pf.on_tick(t, leader(t))


def crash(target: str, start: int, restart_after: int | None = None) -> FaultConfig:
    return FaultConfig(kind="crash", target=target, start=start, restart_after=restart_after)


def test_crash_sends_sigkill_exactly_once_at_its_tick():
    fake = FakeProcs()
    pf = fake.faults(crash("2", 10))
    fake.run(pf, range(0, 30))
    assert fake.signals == [(10, 2, KILL)]
    assert fake.restarts == []
    assert [(k, t, f["agent"], f["signal"]) for k, t, f in fake.logs] == [("crash", 10, 2, "SIGKILL")]
    assert 2 in pf.kill_times


def test_crash_fires_at_the_first_tick_at_or_after_its_start():
    fake = FakeProcs()
    pf = fake.faults(crash("1", 10))
    fake.run(pf, [0, 4, 9, 13, 14, 20])  # telemetry of ticks 10..12 never arrived
    assert fake.signals == [(13, 1, KILL)]


def test_crash_of_the_leader_resolves_to_the_leader_at_that_tick():
    # the leader is 3 until tick 7, then (failover) 2
    fake = FakeProcs()
    pf = fake.faults(crash("leader", 5), crash("leader", 8))
    fake.run(pf, range(12), leader=lambda t: 3 if t < 8 else 2)
    assert fake.signals == [(5, 3, KILL), (8, 2, KILL)]
    assert [f["target"] for _, _, f in fake.logs] == ["leader", "leader"]


def test_restart_happens_restart_after_ticks_after_the_kill():
    fake = FakeProcs()
    pf = fake.faults(crash("2", 10, restart_after=5))
    fake.run(pf, [0, 12, 14, 16, 17, 18, 30])  # killed at 12 (first tick >= 10): restart at 17
    assert fake.signals == [(12, 2, KILL)]
    assert fake.restarts == [(17, 2)]
    assert [k for k, _, _ in fake.logs] == ["crash", "restart"]


def test_restart_on_consecutive_ticks():
    fake = FakeProcs()
    pf = fake.faults(crash("1", 3, restart_after=4))
    fake.run(pf, range(20))
    assert fake.signals == [(3, 1, KILL)]
    assert fake.restarts == [(7, 1)]


def test_freeze_stops_then_continues_after_its_duration():
    fake = FakeProcs()
    pf = fake.faults(FaultConfig(kind="freeze", target="2", start=3, duration_s=0.05))
    fake.run(pf, range(4))
    assert fake.signals == [(3, 2, STOP)]
    fake.tick = None
    pf.poll()  # too early
    assert fake.signals == [(3, 2, STOP)]
    time.sleep(0.08)
    pf.poll()
    assert fake.signals == [(3, 2, STOP), (None, 2, CONT)]
    pf.poll()
    fake.run(pf, range(4, 10))
    assert len(fake.signals) == 2  # once each
    assert fake.stopped == set()


def test_freeze_until_an_end_tick():
    fake = FakeProcs()
    pf = fake.faults(FaultConfig(kind="freeze", target="leader", start=3, end=6))
    fake.run(pf, range(10), leader=lambda t: 3)
    assert fake.signals == [(3, 3, STOP), (6, 3, CONT)]
    assert [k for k, _, _ in fake.logs] == ["freeze", "resume"]
    assert fake.stopped == set()


def test_freeze_end_tick_reached_by_poll_while_waiting():
    fake = FakeProcs()
    pf = fake.faults(FaultConfig(kind="freeze", target="1", start=2, end=5))
    fake.run(pf, range(3))
    pf.poll(4)
    assert fake.signals[-1][2] == STOP
    pf.poll(5)
    assert fake.signals[-1][1:] == (1, CONT)


def test_resume_all_never_leaves_a_stopped_agent():
    fake = FakeProcs()
    pf = fake.faults(
        FaultConfig(kind="freeze", target="1", start=1, end=3),  # frozen and resumed already
        FaultConfig(kind="freeze", target="2", start=2, duration_s=3600.0),  # still frozen
        FaultConfig(kind="freeze", target="3", start=4, end=100),  # still frozen (by tick)
        FaultConfig(kind="freeze", target="3", start=500, duration_s=1.0),  # not reached
        crash("1", 7),
    )
    fake.run(pf, range(10))
    assert fake.stopped == {2, 3}
    pf.resume_all()
    assert fake.stopped == set()
    stops = sum(1 for _, _, s in fake.signals if s == STOP)
    conts = sum(1 for _, _, s in fake.signals if s == CONT)
    assert stops == conts == 3
    # idempotent: a second call (or later polls) sends nothing more
    n_signals = len(fake.signals)
    pf.resume_all()
    pf.poll(200)
    assert len(fake.signals) == n_signals


def test_nothing_happens_before_start_and_channel_faults_are_ignored():
    fake = FakeProcs()
    pf = fake.faults(
        crash("2", 50),
        FaultConfig(kind="partition", agents=[1], start=0),
        FaultConfig(kind="loss", p=1.0),
    )
    fake.run(pf, range(50))
    pf.resume_all()
    assert fake.signals == [] and fake.restarts == [] and fake.logs == []
