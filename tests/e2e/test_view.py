"""Watch / replay / export (licm_swarm.view) on real runs: the .rrd read back with Rerun's own API,
the MCAP read back with ``mcap``, the GIF's frame count, bad input, partial runs, and the live
view leaving a lockstep run's results bit-identical (``sim`` and ``up`` with real processes)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.conftest import CLI

pytest.importorskip("rerun")
pytest.importorskip("mcap")

# metrics fields that depend on the wall clock or the OS, not on what the run computed
VOLATILE = {"wall_time_s", "run_id", "processes", "exit_codes", "up_to_first_tick_s", "command_to_first_tick_s", "detections",
            "detection_latency_ms_max", "world", "supervisor_ticks_per_s"}


def cli(args: list[str], cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], cwd=cwd, capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=timeout,
                          start_new_session=True)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "hexagon"
    proc = cli(["sim", "--shape", "hexagon", "--out", str(out), "--no-plots"], out.parent)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def up_runs(tmp_path_factory) -> tuple[Path, Path]:
    """The same lockstep emulator run without and with ``--view rrd``: a loss window (seeded, so
    reproducible; a crash is not, the tick it lands on depends on timing)."""
    root = tmp_path_factory.mktemp("up")
    runs = []
    for name, extra in (("plain", []), ("viewed", ["--view", "rrd"])):
        out = root / name
        proc = cli(["up", "--shape", "hexagon", "--loss", "0.2@50:150", "--out", str(out), "--quiet", "--no-plots",
                    *extra], root, timeout=240)
        assert proc.returncode == 0, proc.stderr
        runs.append(out)
    return runs[0], runs[1]


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _rrd_column(path: Path, entity: str, component: str) -> tuple[np.ndarray, list]:
    """(ticks, values per tick) of one component of one entity, from the .rrd file (Rerun's reader)."""
    from rerun.chunk import RrdReader

    ticks: list[int] = []
    values: list = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        ticks += rb.column("tick").to_pylist()
        values += rb.column(component).to_pylist()
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], [values[i] for i in order]


def _rrd_entities(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    return {c.entity_path for c in RrdReader(path).stream()}


def test_view_writes_an_rrd_whose_agents_are_the_trajectory(sim_run):
    proc = cli(["view", str(sim_run), "--open", "none"], sim_run.parent)
    assert proc.returncode == 0, proc.stderr
    rrd = sim_run / "run.rrd"
    assert rrd.is_file() and str(rrd) in proc.stdout
    z = _npz(sim_run / "trajectory.npz")
    ticks, positions = _rrd_column(rrd, "/swarm/agents", "Points2D:positions")
    assert ticks.tolist() == z["tick"].tolist()  # one batch of all agents per tick, every tick
    got = np.array(positions, dtype=np.float32)
    assert got.shape == z["q"].shape
    assert np.array_equal(got, z["q"].astype(np.float32))  # Rerun stores positions as float32
    ticks, err = _rrd_column(rrd, "/plots/formation/formation_error", "Scalars:scalars")
    assert ticks.tolist() == z["tick"].tolist()
    assert np.allclose(np.array(err).ravel(), z["formation_error"], rtol=0, atol=0)
    entities = _rrd_entities(rrd)
    for e in ("/swarm/links", "/swarm/graph", "/swarm/trails", "/swarm/obstacles", "/swarm/obstacles/rho_m", "/swarm/target",
              "/plots/network/lambda2", "/plots/clearance/obstacle"):
        assert e in entities, e
    # the ideal channel of the engine: the hexagon's graph stays connected, lambda2 > 0 on every tick
    _, lam = _rrd_column(rrd, "/plots/network/lambda2", "Scalars:scalars")
    assert min(v[0] for v in lam) > 0


def test_export_mcap_has_foxglove_schemas_and_one_message_per_tick(sim_run, tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = tmp_path / "run.mcap"
    proc = cli(["export", str(sim_run), "--format", "mcap", "--out", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr
    z = _npz(sim_run / "trajectory.npz")
    k = len(z["tick"])
    period = round(1e9 / json.loads((sim_run / "scenario.json").read_text())["clock"]["rate_hz"])
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: (summary.schemas[c.schema_id].name, summary.statistics.channel_message_counts[cid])
                    for cid, c in summary.channels.items()}
        assert channels["/swarm/agents"] == ("foxglove.SceneUpdate", k)
        assert channels["/swarm/links"] == ("foxglove.SceneUpdate", k)
        assert channels["/swarm/static"] == ("foxglove.SceneUpdate", 1)
        assert channels["/figures"] == ("licm_swarm.Figures", k)
        assert channels["/events"][0] == "foxglove.Log"
        q = []
        for _, _channel, message, proto in reader.iter_decoded_messages(topics=["/swarm/agents"]):
            entity = proto.entities[0]
            q.append([[s.pose.position.x, s.pose.position.y] for s in entity.spheres])
            assert dict((m.key, m.value) for m in entity.metadata)["tick"] == str(z["tick"][len(q) - 1])
            assert message.log_time == int(z["tick"][len(q) - 1]) * period
    assert np.array_equal(np.array(q), z["q"])  # doubles: exactly the trajectory
    with open(out, "rb") as f:
        figures = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/figures"])]
    assert [r["tick"] for r in figures] == z["tick"].tolist()
    assert np.array_equal(np.array([r["formation_error"] for r in figures]), z["formation_error"])
    assert np.array_equal(np.array([r["leader_distance"] for r in figures]), z["leader_distance"])


def test_export_gif_has_one_frame_per_sampled_tick(sim_run, tmp_path):
    from PIL import Image

    from licm_swarm.view.animate import frame_rows

    out = tmp_path / "paths.gif"
    proc = cli(["export", str(sim_run), "--format", "gif", "--out", str(out), "--frames", "40"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    k = len(_npz(sim_run / "trajectory.npz")["tick"])
    with Image.open(out) as im:
        assert im.n_frames == len(frame_rows(k, 40)) > 30
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    assert (np.abs(last.astype(int) - [214, 39, 40]).sum(axis=2) < 40).any()  # the leader's red is drawn


def test_mp4_has_one_frame_per_sampled_tick(sim_run, tmp_path):
    if not (shutil.which("ffmpeg") and shutil.which("ffprobe")):
        pytest.skip("no ffmpeg here (see test_mp4_without_ffmpeg_is_one_line)")
    from licm_swarm.view.animate import frame_rows

    out = tmp_path / "paths.mp4"
    proc = cli(["export", str(sim_run), "--format", "mp4", "--out", str(out), "--frames", "20"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                            "stream=nb_read_frames,codec_name", "-of", "json", str(out)], capture_output=True, text=True, timeout=60)
    stream = json.loads(probe.stdout)["streams"][0]
    k = len(_npz(sim_run / "trajectory.npz")["tick"])
    assert stream["codec_name"] == "h264" and int(stream["nb_read_frames"]) == len(frame_rows(k, 20))


def test_mp4_without_ffmpeg_is_one_line(sim_run, tmp_path):
    if shutil.which("ffmpeg"):
        pytest.skip("ffmpeg is installed here: the mp4 is written (test_mp4_has_one_frame_per_sampled_tick)")
    proc = cli(["export", str(sim_run), "--format", "mp4", "--out", str(tmp_path / "a.mp4")], tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "ffmpeg" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "a.mp4").exists()


@pytest.mark.parametrize("args, words", [
    (["export", "{run}", "--format", "png"], "--format png"),
    (["export", "{run}", "--format", "gif", "--frames", "0"], "--frames 0"),
    (["export", "{tmp}", "--format", "gif"], "not a run directory"),
    (["view", "{tmp}/nowhere", "--open", "none"], "not a directory"),
    (["view", "{run}", "--open", "tv"], "--open tv"),
    (["sim", "--shape", "triangle", "--view", "tv"], "--view tv"),
])
def test_bad_input_is_one_line_and_exit_2(sim_run, tmp_path, args, words):
    proc = cli([a.format(run=sim_run, tmp=tmp_path) for a in args], tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and words in proc.stderr and "Traceback" not in proc.stderr


def test_without_the_extra_the_commands_say_how_to_install_it(sim_run, tmp_path):
    """rerun and mcap made unimportable: one line naming ``pip install 'licm-swarm[view]'``, exit 2."""
    block = ("import sys\n"
             "class Block:\n"
             "    def find_spec(self, name, path=None, target=None):\n"
             "        if name.split('.')[0] in ('rerun', 'mcap', 'mcap_protobuf'):\n"
             "            raise ImportError(name)\n"
             "sys.meta_path.insert(0, Block())\n"
             "from licm_swarm.cli import main\n"
             "main()\n")
    for args in (["view", str(sim_run)], ["export", str(sim_run), "--format", "mcap"], ["sim", "--shape", "triangle", "--view"]):
        proc = subprocess.run([sys.executable, "-c", block, *args], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                              stdin=subprocess.DEVNULL)
        assert proc.returncode == 2, (args, proc.stderr)
        assert "pip install 'licm-swarm[view]'" in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    assert not (tmp_path / "runs").exists()  # sim --view refused before anything started


def test_a_partial_run_replays_and_exports_what_is_there(sim_run, tmp_path):
    """A supervisor killed mid-run: no trajectory.npz, a torn last line in trajectory.csv, metrics incomplete."""
    part = tmp_path / "partial"
    part.mkdir()
    for name in ("scenario.json", "events.jsonl"):
        shutil.copy(sim_run / name, part / name)
    lines = (sim_run / "trajectory.csv").read_text().splitlines(keepends=True)
    n = 6
    keep = 1 + 100 * n + 3  # the header, 100 whole ticks, half a tick
    (part / "trajectory.csv").write_text("".join(lines[:keep]) + lines[keep][:10])
    (part / "metrics.json").write_text(json.dumps({"complete": False, "mode": "sim", "ticks": 0}))
    proc = cli(["view", str(part), "--open", "none"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "partial run" in proc.stdout
    ticks, positions = _rrd_column(part / "run.rrd", "/swarm/agents", "Points2D:positions")
    assert ticks.tolist() == list(range(100))
    assert np.array_equal(np.array(positions, dtype=np.float32), _npz(sim_run / "trajectory.npz")["q"][:100].astype(np.float32))
    proc = cli(["export", str(part), "--format", "gif", "--frames", "10"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (part / "run.gif").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(sim_run / "scenario.json", empty / "scenario.json")
    (empty / "trajectory.csv").write_text(lines[0])
    proc = cli(["export", str(empty), "--format", "mcap"], tmp_path)
    assert proc.returncode == 2 and "no tick recorded" in proc.stderr and proc.stderr.count("\n") == 1


def test_sim_view_leaves_the_results_bit_identical(sim_run, tmp_path):
    out = tmp_path / "viewed"
    proc = cli(["sim", "--shape", "hexagon", "--out", str(out), "--no-plots", "--view", "rrd"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    plain, viewed = _npz(sim_run / "trajectory.npz"), _npz(out / "trajectory.npz")
    assert plain.keys() == viewed.keys()
    for key in plain:
        assert plain[key].dtype == viewed[key].dtype and plain[key].tobytes() == viewed[key].tobytes(), key
    assert (sim_run / "trajectory.csv").read_bytes() == (out / "trajectory.csv").read_bytes()
    m1, m2 = (json.loads((d / "metrics.json").read_text()) for d in (sim_run, out))
    assert {k: v for k, v in m1.items() if k not in VOLATILE} == {k: v for k, v in m2.items() if k not in VOLATILE}
    ticks, _ = _rrd_column(out / "run.rrd", "/swarm/agents", "Points2D:positions")
    assert ticks.tolist() == plain["tick"].tolist()  # the live view saw every tick


def test_up_view_leaves_lockstep_results_bit_identical_and_records_the_radio(up_runs):
    plain, viewed = up_runs
    for name in ("trajectory.npz", "links.npz"):
        a, b = _npz(plain / name), _npz(viewed / name)
        assert a.keys() == b.keys()
        for key in a:
            assert a[key].tobytes() == b[key].tobytes(), (name, key)
    for name in ("trajectory.csv", "links.csv"):
        assert (plain / name).read_bytes() == (viewed / name).read_bytes(), name
    m1, m2 = (json.loads((d / "metrics.json").read_text()) for d in up_runs)
    assert {k: v for k, v in m1.items() if k not in VOLATILE} == {k: v for k, v in m2.items() if k not in VOLATILE}
    rrd = viewed / "run.rrd"
    z = _npz(viewed / "trajectory.npz")
    ticks, positions = _rrd_column(rrd, "/swarm/agents", "Points2D:positions")
    assert ticks.tolist() == z["tick"].tolist()
    assert np.array_equal(np.array(positions, dtype=np.float32), z["q"].astype(np.float32))
    # the live view had the per-tick drops: its injected-loss total ends at the run's injected loss
    _, injected = _rrd_column(rrd, "/plots/loss/injected", "Scalars:scalars")
    assert injected[-1][0] == m2["injected_loss"] > 0
    # red (dropped) link halves are drawn inside the loss window only
    ticks, colors = _rrd_column(rrd, "/swarm/links", "LineStrips2D:colors")
    red = [t for t, c in zip(ticks.tolist(), colors) if any((v >> 8) & 0xFFFFFF == 0xD62728 for v in c)]
    assert red and 50 <= min(red) and max(red) < 160
    # the fault windows as lanes
    assert "/faults/0" in _rrd_entities(rrd)
    # the replay of the run recorded without the view (links.npz, links_ticks.npz) draws the same radio
    proc = cli(["view", str(plain), "--open", "none"], plain)
    assert proc.returncode == 0 and "links_ticks.npz" in proc.stdout, proc.stdout + proc.stderr
    for entity, component in (("/plots/loss/injected", "Scalars:scalars"), ("/plots/loss/unaccounted", "Scalars:scalars"),
                              ("/swarm/links", "LineStrips2D:colors"), ("/plots/network/lambda2", "Scalars:scalars")):
        live_ticks, live = _rrd_column(rrd, entity, component)
        replay_ticks, replay = _rrd_column(plain / "run.rrd", entity, component)
        assert live_ticks.tolist() == replay_ticks.tolist() and live == replay, entity


def test_a_frozen_agent_is_drawn_frozen_live_and_in_the_replay(tmp_path):
    """``--freeze 2@100:0.5s`` on the realtime clock (lockstep would hold the clock while it is
    frozen): agent 2 cyan from tick 100 until it resumes, in the live view (the supervisor's freeze /
    resume events) and in the replay (the same events from events.jsonl)."""
    out = tmp_path / "frozen"
    proc = cli(["up", "--shape", "triangle", "--clock", "realtime", "--rate", "100", "--freeze", "2@100:0.5s", "--out", str(out),
                "--quiet", "--no-plots", "--view", "rrd"], tmp_path, timeout=240)
    assert proc.returncode in (0, 1), proc.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    frozen_at = next(e["tick"] for e in events if e["kind"] == "freeze")
    resumed_at = next(e["tick"] for e in events if e["kind"] == "resume")
    cyan = 0x17BECF

    def frozen_ticks(rrd: Path) -> list[int]:
        ticks, colors = _rrd_column(rrd, "/swarm/agents", "Points2D:colors")
        return [t for t, c in zip(ticks.tolist(), colors) if (c[1] >> 8) == cyan]  # agent 2 is the second point

    live = frozen_ticks(out / "run.rrd")
    assert cli(["view", str(out), "--open", "none"], tmp_path).returncode == 0
    replay = frozen_ticks(out / "run.rrd")
    assert resumed_at > frozen_at + 1
    assert replay == list(range(frozen_at, resumed_at))
    # the live view marks it from the tick it handles after the event (the supervisor logs it between two telemetry messages)
    assert live and frozen_at <= min(live) <= frozen_at + 2 and resumed_at - 3 <= max(live) <= resumed_at
