"""Rerun view: replay from MCAP equals live logging; what is drawn matches the data.

Oracles: the live .rrd and the replayed .rrd, read back with
``rerun.chunk.RrdReader``, have the same entities, row counts and component
values; row counts equal independently computed frame/sample counts; drawn
positions, colours, arrows and running RMS equal direct numpy computations;
``rerun rrd verify`` and ``rerun mcap check`` accept the files.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from harness.cancel import CancelToken
from harness.io import view as view_module
from harness.cli import replay_main
from harness.io.mcap_reader import read_recording
from harness.io.mcap_schema import TOPIC_U, TOPIC_W, TOPIC_Y
from harness.io.mcap_writer import McapRecorder
from harness.io.partial_files import partial_path
from harness.io.viewer import ViewerError, open_viewer, rerun_binary
from harness.sim.truss import build_truss
from harness.io.view import (
    AUTO_DISPLAY_FRACTION,
    DEFAULT_FLUSH_EVERY_S,
    ENTITY_BARS,
    ENTITY_FORCES,
    ENTITY_NODES,
    STRAIN_COLORMAP_RGB,
    VIEW_METADATA,
    RunningMeanSquare,
    RunView,
    default_blueprint,
    replay,
    strain_colors,
)

DT_S = 1e-3
N_SAMPLES = 2000
BLOCK = 200
FRAME_RATE_HZ = 30.0
COV_RATE_HZ = 100.0
ANALYTIC = {TOPIC_Y: 2.4, TOPIC_U: 1.7}
REPO = Path(__file__).resolve().parents[3]
#: The harness's own lookup (bundled with rerun-sdk, a dependency): found without an activated venv.
RERUN = rerun_binary()


def expected_ticks(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Independent oracle: the first sample at or after each tick k / rate."""
    ticks = np.arange(0, int(np.ceil(t_s[-1] * rate_hz)) + 1) / rate_hz
    idx = np.searchsorted(t_s, ticks - 1e-12, side="left")
    return np.unique(idx[idx < t_s.size])


def screen(xz):
    out = np.array(xz, dtype=float)
    out[..., 1] *= -1
    return out


def rrd_content(path) -> dict:
    """{(entity, static): {"rows": n, "time": (n,) ns, component: [row values]}}, rows in time order."""
    parts: dict = {}
    for chunk in RrdReader(path).stream().to_chunks():
        parts.setdefault((chunk.entity_path, chunk.is_static), []).append(chunk.to_record_batch())
    out = {}
    for key, batches in parts.items():
        cols = [n for n in batches[0].schema.names if n != "rerun.controls.RowId"]
        timeline = next((n for n in cols if n in ("sim_time", "impulse_time")), None)
        entry = {"rows": sum(b.num_rows for b in batches)}
        time_ns = (np.concatenate([b.column(timeline).cast("int64").to_numpy() for b in batches])
                   if timeline else np.zeros(entry["rows"], dtype=np.int64))
        order = np.argsort(time_ns, kind="stable")
        entry["time"] = time_ns[order]
        for name in cols:
            if name != timeline:
                values = sum((b.column(name).to_pylist() for b in batches), [])
                entry[name] = [values[i] for i in order]
        out[key] = entry
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory, truss, geometry):
    """A synthetic run logged live to live.rrd and recorded to run.mcap (+ plain.mcap without view metadata)."""
    d = tmp_path_factory.mktemp("view")
    rng = np.random.default_rng(424242)
    t = np.arange(N_SAMPLES) * DT_S
    data = {"t": t, "y": rng.standard_normal((N_SAMPLES, 6)), "u": 3.0 * rng.standard_normal((N_SAMPLES, 3)),
            "w": rng.standard_normal((N_SAMPLES, 3)), "q": 1e-4 * rng.standard_normal((N_SAMPLES, truss.n_dof)),
            "imp": rng.standard_normal((300, 6))}
    data["q"][:BLOCK] = 0.0  # the truss starts at rest: the auto scales are fixed at the 2nd block
    data["u"][:BLOCK] = 0.0
    signals = ((TOPIC_Y, "y", truss.sensor_names, "m/s"), (TOPIC_U, "u", truss.actuator_names, "N"),
               (TOPIC_W, "w", truss.actuator_names, "N"))
    topics = [s[0] for s in signals] + ["/impulse/u_t9_z"]
    viewer = open_viewer("save", rrd_path=d / "live.rrd", recording_id="run",
                         blueprint=default_blueprint(geometry, topics))
    view = RunView(viewer.rec, geometry, analytic_rms=ANALYTIC, frame_rate_hz=FRAME_RATE_HZ,
                   covariance_rate_hz=COV_RATE_HZ)
    with McapRecorder(d / "run.mcap", geometry=geometry, frame_rate_hz=FRAME_RATE_HZ) as rec, \
            McapRecorder(d / "plain.mcap", geometry=geometry, frame_rate_hz=FRAME_RATE_HZ) as plain:
        for a in range(0, N_SAMPLES, BLOCK):
            tb = t[a:a + BLOCK]
            for topic, key, names, unit in signals:
                for r in (rec, plain):
                    r.add_signal_block(topic, tb, data[key][a:a + BLOCK], names=names, units=unit)
                view.log_signal(topic, tb, data[key][a:a + BLOCK], names=names, units=unit)
            for r in (rec, plain):
                r.add_truss_frames(tb, data["q"][a:a + BLOCK])
            view.log_truss(tb, data["q"][a:a + BLOCK], u=data["u"][a:a + BLOCK])
        t_imp = np.arange(300) * DT_S
        for r in (rec, plain):
            r.add_signal_block("/impulse/u_t9_z", t_imp, data["imp"], names=truss.sensor_names, units="m/s",
                               timeline="impulse_time")
        view.log_signal("/impulse/u_t9_z", t_imp, data["imp"], names=truss.sensor_names, units="m/s",
                        timeline="impulse_time")
        view.flush()
        rec.add_metadata(VIEW_METADATA, view.view_metadata())
    viewer.close()
    replayed = replay(d / "run.mcap", mode="save", rrd_path=d / "replay.rrd", recording_id="run")
    replay(d / "plain.mcap", mode="save", rrd_path=d / "plain.rrd", recording_id="run")
    return {"dir": d, "data": data, "view": view, "replayed": replayed}


def test_replay_equals_live(run):
    """Same entities, same row counts, same values (wall-clock recording properties excepted)."""
    live, rep = rrd_content(run["dir"] / "live.rrd"), rrd_content(run["dir"] / "replay.rrd")
    assert set(live) == set(rep)
    assert {k: v["rows"] for k, v in live.items()} == {k: v["rows"] for k, v in rep.items()}
    for key in live:
        if key[0] == "/__properties":
            continue
        assert live[key].keys() == rep[key].keys(), key
        for name in live[key]:
            if name == "time":
                assert np.array_equal(live[key]["time"], rep[key]["time"]), key
            else:
                assert live[key][name] == rep[key][name], (key, name)
    assert len(RrdReader(run["dir"] / "live.rrd").blueprints()) == 1
    assert len(RrdReader(run["dir"] / "replay.rrd").blueprints()) == 1
    assert [e.recording_id for e in RrdReader(run["dir"] / "replay.rrd").recordings()] == ["run"]


def test_entities_and_row_counts_follow_the_data(run, geometry):
    c = rrd_content(run["dir"] / "replay.rrd")
    t = run["data"]["t"]
    frames = expected_ticks(t, FRAME_RATE_HZ)
    cov = expected_ticks(t, COV_RATE_HZ)
    rows = {k: v["rows"] for k, v in c.items()}
    assert rows == {
        ("/__properties", True): 1,
        ("/truss/undeformed", True): 1, ("/truss/supports", True): 1, ("/truss/sensors", True): 1,
        ("/truss/legend/colors", True): 1, ("/truss/legend/labels", True): 1,
        (ENTITY_BARS, False): frames.size, (ENTITY_NODES, False): frames.size, (ENTITY_FORCES, False): frames.size,
        (ENTITY_NODES, True): 1, (ENTITY_FORCES, True): 1,  # colour and size of nodes and arrows
        ("/signals/y", True): 1, ("/signals/y", False): N_SAMPLES,
        ("/signals/u", True): 1, ("/signals/u", False): N_SAMPLES,
        ("/signals/w", True): 1, ("/signals/w", False): N_SAMPLES,
        ("/impulse/u_t9_z", True): 1, ("/impulse/u_t9_z", False): 300,
        ("/covariance/y", True): 1, ("/covariance/y", False): cov.size,
        ("/covariance/u", True): 1, ("/covariance/u", False): cov.size,
    }
    assert np.array_equal(c[(ENTITY_BARS, False)]["time"], np.round(t[frames] * 1e9).astype(np.int64))
    assert all(len(r) == geometry.n_bars for r in c[(ENTITY_BARS, False)]["LineStrips2D:strips"])
    assert all(len(r) == geometry.n_nodes for r in c[(ENTITY_NODES, False)]["Points2D:positions"])
    assert all(len(r) == 3 for r in c[(ENTITY_FORCES, False)]["Arrows2D:vectors"])
    assert c[("/signals/y", True)]["SeriesLines:names"] == [[f"{n} [m/s]" for n in build_truss().sensor_names]]
    assert np.array_equal(np.array(c[("/signals/y", False)]["Scalars:scalars"]), run["data"]["y"])
    assert np.array_equal(c[("/impulse/u_t9_z", False)]["time"], np.round(np.arange(300) * DT_S * 1e9))


def test_drawn_truss_matches_the_data(run, geometry):
    """Positions, strain colours and arrows from the replayed file against direct numpy."""
    data, style = run["data"], run["view"].style
    c = rrd_content(run["dir"] / "replay.rrd")
    frames = expected_ticks(data["t"], FRAME_RATE_HZ)
    q = data["q"][frames]
    disp = np.zeros((frames.size, geometry.n_nodes, 2))
    disp[:, geometry.dof_node, geometry.dof_dir] = q
    # auto magnification, fixed at the first flush: the blocks up to the one whose last frame is
    # FLUSH_EVERY_S after the first frame; its largest displacement is drawn as 10 % of a bay
    block_of = frames // BLOCK
    last_block = next(b for b in range(N_SAMPLES // BLOCK)
                      if data["t"][frames[block_of == b][-1]] - data["t"][frames[0]] >= DEFAULT_FLUSH_EVERY_S)
    in_first = block_of <= last_block
    d_max = np.hypot(disp[in_first, :, 0], disp[in_first, :, 1]).max()
    assert style.magnification == pytest.approx(AUTO_DISPLAY_FRACTION * geometry.bay_length_m / d_max, rel=1e-14)
    expected = screen(geometry.node_xy + style.magnification * disp).astype(np.float32)
    assert np.array_equal(np.array(c[(ENTITY_NODES, False)]["Points2D:positions"], dtype=np.float32), expected)
    strips = np.array(c[(ENTITY_BARS, False)]["LineStrips2D:strips"], dtype=np.float32)
    assert np.array_equal(strips, expected[:, geometry.bars])
    # colours: linearized strain on the diverging map; the largest |strain| of that block at an end colour
    packed = np.array(c[(ENTITY_BARS, False)]["LineStrips2D:colors"], dtype=np.uint32)
    rgb = np.stack([(packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255], axis=-1)
    rel = disp[:, geometry.bars[:, 1]] - disp[:, geometry.bars[:, 0]]
    e = (geometry.node_xy[geometry.bars[:, 1]] - geometry.node_xy[geometry.bars[:, 0]]) / geometry.bar_length_m[:, None]
    strain = np.einsum("nbk,bk->nb", rel, e) / geometry.bar_length_m
    assert np.array_equal(rgb, strain_colors(strain, style.strain_limit))
    k, b = np.unravel_index(np.argmax(np.where(in_first[:, None], np.abs(strain), 0)), strain.shape)
    assert np.array_equal(rgb[k, b], STRAIN_COLORMAP_RGB[2 if strain[k, b] > 0 else 0])
    assert np.array_equal(rgb[0], np.tile(STRAIN_COLORMAP_RGB[1], (geometry.n_bars, 1)))  # at rest: grey
    # arrows: at the deformed actuated nodes, along +z (drawn -y) for the three z actuators
    u = data["u"][frames]
    vec = np.array(c[(ENTITY_FORCES, False)]["Arrows2D:vectors"], dtype=np.float32)
    assert np.all(geometry.dof_dir[geometry.actuator_dof] == 1)
    assert np.array_equal(vec[..., 0], np.zeros_like(u, dtype=np.float32))
    assert np.array_equal(vec[..., 1], (-(style.force_scale_m_n * u)).astype(np.float32))
    origins = np.array(c[(ENTITY_FORCES, False)]["Arrows2D:origins"], dtype=np.float32)
    assert np.array_equal(origins, expected[:, geometry.dof_node[geometry.actuator_dof]])


def test_plain_replay_scales_to_all_frames(run, geometry):
    """Without view metadata the replay's largest drawn displacement is exactly 10 % of a bay."""
    c = rrd_content(run["dir"] / "plain.rrd")
    pos = np.array(c[(ENTITY_NODES, False)]["Points2D:positions"], dtype=float)
    drawn = np.hypot(*(pos - screen(geometry.node_xy)).transpose(2, 0, 1))
    assert drawn.max() == pytest.approx(AUTO_DISPLAY_FRACTION * geometry.bay_length_m, rel=1e-5)  # float32
    assert c[(ENTITY_NODES, False)]["rows"] == expected_ticks(run["data"]["t"], FRAME_RATE_HZ).size
    assert c[("/covariance/y", True)]["SeriesLines:names"] == [["running RMS |y|"]]  # no analytic known


def test_running_rms_against_direct_computation(run):
    data = run["data"]
    c = rrd_content(run["dir"] / "replay.rrd")
    cov = expected_ticks(data["t"], COV_RATE_HZ)
    for topic, key in ((TOPIC_Y, "y"), (TOPIC_U, "u")):
        entity = "/covariance/" + key
        got = np.array(c[(entity, False)]["Scalars:scalars"])
        x2 = np.sum(data[key] ** 2, axis=1)
        direct = np.sqrt(np.array([x2[: i + 1].sum() / (i + 1) for i in cov]))
        assert np.allclose(got[:, 0], direct, rtol=1e-12, atol=0)
        assert np.all(got[:, 1] == ANALYTIC[topic])
        assert c[(entity, True)]["SeriesLines:names"] == [[f"running RMS |{key}|", f"analytic RMS |{key}|"]]
    # sanity of the estimator on unit-variance white noise: sigma^2 -> width (6 channels)
    assert np.array(c[("/covariance/y", False)]["Scalars:scalars"])[-1, 0] ** 2 == pytest.approx(6, rel=0.1)


def test_series_colours_are_distinct(run):
    """Every signal's columns, and running vs analytic RMS, are drawn in different colours."""
    c = rrd_content(run["dir"] / "replay.rrd")
    for entity in ("/signals/y", "/signals/u", "/covariance/y", "/covariance/u"):
        colors = c[(entity, True)]["SeriesLines:colors"][0]
        assert len(colors) == len(c[(entity, True)]["SeriesLines:names"][0]) == len(set(colors)), entity


def test_running_mean_square_is_blocking_independent():
    rng = np.random.default_rng(8)
    x = rng.standard_normal((1000, 3))
    whole = RunningMeanSquare().update(x)
    acc = RunningMeanSquare()
    parts = np.concatenate([acc.update(x[a:b]) for a, b in ((0, 1), (1, 333), (333, 334), (334, 1000))])
    assert np.array_equal(parts, whole) and acc.n_samples == 1000


def test_rerun_cli_verifies_files(run):
    d = run["dir"]
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    for args in (["rrd", "verify", str(d / "live.rrd"), str(d / "replay.rrd")], ["mcap", "check", str(d / "run.mcap")]):
        out = subprocess.run([RERUN, *args], capture_output=True, text=True, timeout=60, env=env)
        assert out.returncode == 0, (args, out.stdout, out.stderr)
    cut = d / "cut.mcap"
    cut.write_bytes((d / "run.mcap").read_bytes()[:5000])
    out = subprocess.run([RERUN, "mcap", "check", str(cut)], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode != 0


# --------------------------------------------------------------------------- viewer modes and CLI entry


def test_open_viewer_errors(tmp_path, monkeypatch):
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    if sys.platform == "linux":
        with pytest.raises(ViewerError, match="no display"):
            open_viewer("spawn")
    with pytest.raises(ValueError, match="'browser'"):
        open_viewer("browser")
    with pytest.raises(ValueError, match="rrd_path"):
        open_viewer("save")
    (tmp_path / "x.rrd").write_bytes(b"keep")
    with pytest.raises(ViewerError, match="x.rrd: file exists"):
        open_viewer("save", rrd_path=tmp_path / "x.rrd")
    assert (tmp_path / "x.rrd").read_bytes() == b"keep"


def test_save_mode_writes_the_partial_name_until_closed(geometry, truss, tmp_path):
    """While open only ``v.partial.rrd`` exists; a clean close leaves only ``v.rrd``, finished and verified."""
    final = tmp_path / "v.rrd"
    viewer = open_viewer("save", rrd_path=final, blueprint=default_blueprint(geometry, [TOPIC_Y]))
    assert viewer.rrd_path == final and viewer.partial_path == partial_path(final) == tmp_path / "v.partial.rrd"
    t = np.arange(BLOCK) * DT_S
    with RunView(viewer.rec, geometry) as view:
        view.log_signal(TOPIC_Y, t, np.ones((BLOCK, 6)), names=truss.sensor_names, units="m/s")
        view.log_truss(t, 1e-4 * np.ones((BLOCK, geometry.n_dof)))
    viewer.rec.flush()
    assert [p.name for p in tmp_path.iterdir()] == ["v.partial.rrd"]
    viewer.close()
    assert [p.name for p in tmp_path.iterdir()] == ["v.rrd"]
    rows = rrd_content(final)
    assert rows[("/signals/y", False)]["rows"] == BLOCK
    assert rows[(ENTITY_NODES, False)]["rows"] == expected_ticks(t, FRAME_RATE_HZ).size
    viewer.close()  # again: nothing changes
    assert [p.name for p in tmp_path.iterdir()] == ["v.rrd"]
    out = subprocess.run([RERUN, "rrd", "verify", str(final)], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert out.returncode == 0, (out.stdout, out.stderr)


def test_save_mode_refuses_an_existing_partial_file(tmp_path):
    (tmp_path / "x.partial.rrd").write_bytes(b"keep")
    with pytest.raises(ViewerError, match="x.rrd: x.partial.rrd exists"):
        open_viewer("save", rrd_path=tmp_path / "x.rrd")
    assert [p.name for p in tmp_path.iterdir()] == ["x.partial.rrd"]
    assert (tmp_path / "x.partial.rrd").read_bytes() == b"keep"


def test_failed_replay_leaves_no_rrd(run, tmp_path, monkeypatch):
    """A replay that raises half-way (here: while logging) publishes nothing and removes its partial file."""
    def fail(*args, **kwargs):
        raise RuntimeError("logging failed")

    monkeypatch.setattr(view_module, "view_for_recording", fail)
    with pytest.raises(RuntimeError, match="logging failed"):
        replay(run["dir"] / "run.mcap", mode="save", rrd_path=tmp_path / "f.rrd")
    assert list(tmp_path.iterdir()) == []


def test_none_mode_accepts_logging(geometry, tmp_path):
    viewer = open_viewer("none")
    with RunView(viewer.rec, geometry) as view:
        assert view.log_truss(np.arange(100) * DT_S, np.ones((100, geometry.n_dof)) * 1e-4) == 3
        with pytest.raises(ValueError, match="u has shape"):
            view.log_truss(np.arange(100, 200) * DT_S, np.zeros((100, geometry.n_dof)), u=np.zeros((100, 2)))
        with pytest.raises(ValueError, match="not after the previous block"):
            view.log_truss(np.arange(100) * DT_S, np.zeros((100, geometry.n_dof)))
    viewer.close()
    assert list(tmp_path.iterdir()) == []


def test_replay_main_exit_codes(run, tmp_path, capsys, monkeypatch):
    assert replay_main(tmp_path / "missing.mcap", save=tmp_path / "o.rrd") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.mcap: no such file" in err[0]
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 100)
    assert replay_main(tmp_path / "junk.mcap", save=tmp_path / "o.rrd") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "junk.mcap" in err[0]
    assert replay_main(run["dir"] / "run.mcap") == 2
    assert "choose exactly one" in capsys.readouterr().err
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    if sys.platform == "linux":
        assert replay_main(run["dir"] / "run.mcap", spawn=True) == 2
        assert "no display" in capsys.readouterr().err
    assert replay_main(run["dir"] / "run.mcap", save=tmp_path / "o.rrd") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.mcap", "o.rrd"]  # no partial left
    assert rrd_content(tmp_path / "o.rrd")[(ENTITY_NODES, False)]["rows"] == \
        read_recording(run["dir"] / "run.mcap").frames.t_s.size


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening_addresses(port: int) -> set[str] | None:
    """IPv4 addresses listening on ``port`` from /proc/net/tcp (None where that file does not exist)."""
    table = Path("/proc/net/tcp")
    if not table.exists():
        return None
    out = set()
    for line in table.read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if state == "0A" and int(p, 16) == port:
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return out


def test_serve_refuses_a_busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ViewerError, match=f"port {s.getsockname()[1]} on 127.0.0.1 is in use"):
            open_viewer("serve", grpc_port=s.getsockname()[1], web_port=_free_port())


SERVE_CHILD = textwrap.dedent("""
    import sys
    from harness.cli import replay_main
    sys.exit(replay_main(sys.argv[1], serve=True, grpc_port=int(sys.argv[2]), web_port=int(sys.argv[3])))
""")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the late viewer's file is still open
def test_serve_mode_serves_the_web_viewer(run, tmp_path):
    grpc_port, web_port = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-c", SERVE_CHILD, str(run["dir"] / "run.mcap"), str(grpc_port),
                             str(web_port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), "RERUN_ANALYTICS": "0"},
                            # a background shell's job inherits SIGINT ignored, which signals_cancel respects
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        assert line.startswith(f"Rerun web viewer: http://127.0.0.1:{web_port}/?url=rerun%2Bhttp"), line
        assert f"{grpc_port}" in line
        assert proc.stdout.readline().startswith("serving")
        deadline = time.monotonic() + 20
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as resp:
                    assert resp.status == 200 and b"<html" in resp.read().lower()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        with socket.create_connection(("127.0.0.1", grpc_port), timeout=5):
            pass
        assert listening_addresses(grpc_port) in ({"127.0.0.1"}, None)  # localhost only
        assert listening_addresses(web_port) in ({"127.0.0.1"}, None)
        # a late viewer gets the whole run from the server
        got = tmp_path / "from_server.rrd"
        saver = subprocess.Popen([RERUN, "--save", str(got), f"rerun+http://127.0.0.1:{grpc_port}/proxy"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 env={**os.environ, "RERUN_ANALYTICS": "0"})
        try:
            expected = {k: v["rows"] for k, v in rrd_content(run["dir"] / "replay.rrd").items()
                        if k[0] != "/__properties"}
            deadline, rows = time.monotonic() + 20, {}
            while time.monotonic() < deadline:
                time.sleep(0.5)
                try:
                    rows = {k: v["rows"] for k, v in rrd_content(got).items() if k[0] != "/__properties"}
                except Exception:  # noqa: BLE001 (file still being written)
                    continue
                if rows == expected:
                    break
            assert rows == expected
        finally:
            saver.terminate()
            saver.wait(timeout=10)
    finally:
        proc.send_signal(2)
        proc.wait(timeout=30)
        proc.stdout.close()
    assert proc.returncode == 0


class FakeServer:
    def __init__(self):
        self.returncode = None

    def poll(self):
        return self.returncode


class FakeServeViewer:
    """What ``replay(mode="serve")`` returns, without starting a Rerun server."""

    def __init__(self):
        self.server = FakeServer()
        self.closed = False

    def close(self):
        self.closed = True


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_serve_waits_until_a_real_signal_then_closes(monkeypatch, capsys, signum):
    """``--serve`` waits inside ``signals_cancel``: a real SIGINT or SIGTERM (from a timer thread) ends the
    wait within one poll, the server is stopped, the exit code is 0 and the handlers are restored."""
    fake = FakeServeViewer()
    monkeypatch.setattr(view_module, "replay", lambda *a, **k: fake)
    monkeypatch.setattr("harness.cli.SERVE_POLL_S", 0.01)
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)  # known handlers (SIGINT may be inherited ignored)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        before = {s: signal.getsignal(s) for s in saved}
        timer = threading.Timer(0.2, os.kill, args=(os.getpid(), signum))
        timer.start()
        try:
            assert replay_main("any.mcap", serve=True) == 0
        finally:
            timer.cancel()
        assert {s: signal.getsignal(s) for s in saved} == before
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
    assert fake.closed
    assert capsys.readouterr().out.splitlines() == ["serving; press Ctrl-C to stop"]


def test_serve_stops_on_the_callers_token(monkeypatch):
    """With the CLI's token (already cancelled: a signal before the wait) serving stops at once."""
    fake = FakeServeViewer()
    monkeypatch.setattr(view_module, "replay", lambda *a, **k: fake)
    token = CancelToken()
    token.cancel()
    assert replay_main("any.mcap", serve=True, cancel=token) == 0 and fake.closed


def test_serve_returns_when_the_server_exits(monkeypatch):
    fake = FakeServeViewer()
    fake.server.returncode = 1
    monkeypatch.setattr(view_module, "replay", lambda *a, **k: fake)
    assert replay_main("any.mcap", serve=True) == 0 and fake.closed


def test_replay_main_rejects_bad_view_metadata(tmp_path, geometry, capsys):
    with McapRecorder(tmp_path / "bad_view.mcap", geometry=geometry) as rec:
        rec.add_truss_frames(np.arange(10) * DT_S, np.zeros((10, geometry.n_dof)))
        rec.add_metadata(VIEW_METADATA, {"magnification": "-1", "strain_limit": "1e-6", "force_scale_m_n": "0.1"})
    assert replay_main(tmp_path / "bad_view.mcap", save=tmp_path / "o.rrd") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad_view.mcap: metadata record 'view'" in err[0] and "-1" in err[0]
    assert not (tmp_path / "o.rrd").exists()
