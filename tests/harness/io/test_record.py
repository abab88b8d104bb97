"""MCAP record: exact round trip, independent decoding, corruption, interrupts.

Oracles: arrays come back bit for bit; the Foxglove channels and the embedded
schemas are decoded by mcap-protobuf-support's generic decoder (not our
classes); decimation is checked against an independent ``searchsorted``
construction; statistics and CRCs are read with mcap's own seeking reader.
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from harness.cancel import Cancelled, CancelToken, signals_cancel
from harness.io.mcap_reader import read_recording
from harness.io.mcap_recovery import recover_mcap
from harness.io.mcap_schema import (
    FORMAT_METADATA,
    TOPIC_FRAMES_Q,
    TOPIC_GEOMETRY,
    TOPIC_NODES,
    TOPIC_SCENE,
    TOPIC_U,
    TOPIC_XHAT,
    TOPIC_Y,
    FrameDecimator,
    RecordingError,
    RecordingExistsError,
)
from harness.io.mcap_writer import McapRecorder
from harness.io.partial_files import final_path, is_partial_path, partial_path
from harness.sim.truss import TrussGeometry, TrussLayout, TrussSpec, build_truss

DT_S = 1e-3
FRAME_RATE_HZ = 30.0
REPO = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize("spec", [TrussSpec(), TrussSpec(n_bays=3, pattern="x-braced", fixed_nodes=(), actuators=(("t3", "z"),),
                                                   extra_sensors=(("b1", "x"),))],
                         ids=["truss36", "x-braced free-free"])
def test_geometry_is_the_truss_layout_with_the_stiffness_kinematics(spec):
    """``TrussGeometry.from_truss`` copies the ``Truss``'s layout (one definition, ``TrussLayout``), and the
    kinematics there are the ones K is assembled from: EA/L gives back the bar lengths, and the bars'
    strain energy sum_b k_b (L_b eps_b)^2 / 2 equals q^T K q / 2 for any q (Eq. of ``build_truss``)."""
    truss = build_truss(spec)
    g = TrussGeometry.from_truss(truss)
    for f in dataclasses.fields(TrussLayout):
        assert np.array_equal(getattr(g, f.name), getattr(truss, f.name)), f.name
    np.testing.assert_array_equal(g.actuator_dof, truss.actuator_dof)
    np.testing.assert_array_equal(g.sensor_dof, truss.sensor_dof)
    np.testing.assert_allclose(truss.bar_length_m, spec.ea_n / truss.bar_stiffness_n_m, rtol=1e-14)
    q = np.random.default_rng(7).standard_normal((4, truss.n_dof))
    elongation = truss.bar_length_m * g.bar_strain(q)
    energy_bars = 0.5 * (truss.bar_stiffness_n_m * elongation ** 2).sum(axis=1)
    energy_k = 0.5 * np.einsum("ni,ij,nj->n", q, truss.K, q)
    np.testing.assert_allclose(energy_bars, energy_k, rtol=1e-12)
    stretch = np.zeros((1, truss.n_dof))
    stretch[0, truss.dof_index("b1", "x")] = 1e-3  # pulls b1 away from b0 along the bottom chord (bar 0)
    assert tuple(truss.bars[0]) == (0, 1)
    assert g.bar_strain(stretch)[0, 0] == pytest.approx(1e-3 / spec.bay_length_m, rel=1e-12)  # tension is positive


def expected_frames(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Independent oracle: the first sample at or after each tick k / rate."""
    ticks = np.arange(0, int(np.ceil(t_s[-1] * rate_hz)) + 1) / rate_hz
    idx = np.searchsorted(t_s, ticks - 1e-12, side="left")
    return np.unique(idx[idx < t_s.size])


def synthetic_run(truss, rng, *, n: int, block_sizes):
    """Blocks of (t, y, u, xhat, q) like a closed-loop run; block sizes cycle."""
    t = np.arange(n) * DT_S
    data = {"t": t, "y": rng.standard_normal((n, 6)), "u": rng.standard_normal((n, 3)),
            "xhat": rng.standard_normal((n, 4)), "q": 1e-4 * rng.standard_normal((n, truss.n_dof))}
    edges, k, i = [0], 0, 0
    while edges[-1] < n:
        edges.append(min(n, edges[-1] + block_sizes[i % len(block_sizes)]))
        i += 1
    return data, list(zip(edges[:-1], edges[1:]))


def write_run(path, truss, geometry, data, blocks, **kw):
    units_xhat = ("m", "m", "m/s", "m/s")
    with McapRecorder(path, geometry=geometry, metadata={"run": {"seed": "7", "dt_s": "0.001"}},
                      frame_rate_hz=FRAME_RATE_HZ, **kw) as rec:
        for a, b in blocks:
            t = data["t"][a:b]
            rec.add_signal_block(TOPIC_Y, t, data["y"][a:b], names=truss.sensor_names, units="m/s")
            rec.add_signal_block(TOPIC_U, t, data["u"][a:b], names=truss.actuator_names, units="N")
            rec.add_signal_block(TOPIC_XHAT, t, data["xhat"][a:b], names=("x0", "x1", "x2", "x3"), units=units_xhat)
            rec.add_truss_frames(t, data["q"][a:b])
        rec.add_signal_block("/impulse/u_t9_z", data["t"][:50], data["y"][:50], names=truss.sensor_names,
                             units="m/s", timeline="impulse_time")
        rec.add_metadata("config", {"truss.n_bays": "9"})
        buf = io.BytesIO()
        np.savez(buf, K=truss.K, M=truss.M)
        rec.add_attachment("truss.npz", buf.getvalue(), "application/x-npz")
        rec.add_attachment("config.toml", b"[truss]\nn_bays = 9\n", "application/toml")
    return rec


@pytest.fixture(scope="module")
def run(tmp_path_factory, truss, geometry):
    rng = np.random.default_rng(20240601)
    data, blocks = synthetic_run(truss, rng, n=2345, block_sizes=[100, 37, 250, 1])
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    rec = write_run(path, truss, geometry, data, blocks)
    return path, data, blocks, rec


def test_round_trip_is_exact(run, truss, geometry):
    path, data, blocks, _ = run
    r = read_recording(path)
    assert set(r.signals) == {TOPIC_Y, TOPIC_U, TOPIC_XHAT, "/impulse/u_t9_z"}
    for topic, key in ((TOPIC_Y, "y"), (TOPIC_U, "u"), (TOPIC_XHAT, "xhat")):
        s = r.signals[topic]
        assert np.array_equal(s.t_s, data["t"]) and np.array_equal(s.values, data[key])
        assert s.n_blocks == len(blocks) and s.timeline == "sim_time"
    assert r.signals[TOPIC_Y].names == truss.sensor_names and r.signals[TOPIC_Y].units == ("m/s",) * 6
    assert r.signals[TOPIC_XHAT].units == ("m", "m", "m/s", "m/s")
    imp = r.signals["/impulse/u_t9_z"]
    assert imp.timeline == "impulse_time" and np.array_equal(imp.values, data["y"][:50])
    assert r.metadata == {"run": {"seed": "7", "dt_s": "0.001"}, "config": {"truss.n_bays": "9"}}
    assert r.attachments["config.toml"] == b"[truss]\nn_bays = 9\n"
    assert r.attachment_media_types == {"truss.npz": "application/x-npz", "config.toml": "application/toml"}
    npz = np.load(io.BytesIO(r.attachments["truss.npz"]))
    assert np.array_equal(npz["K"], truss.K) and np.array_equal(npz["M"], truss.M)
    g = r.geometry
    assert g.node_names == truss.node_names and g.dof_names == truss.dof_names
    for key in ("node_xy", "bars", "dof_node", "dof_dir"):
        assert np.array_equal(getattr(g, key), getattr(truss, key)), key
    assert g.actuator_names == truss.actuator_names and g.sensor_names == truss.sensor_names
    assert np.array_equal(truss.B_force[g.actuator_dof, np.arange(3)], np.ones(3))
    assert np.array_equal(truss.C_vel[np.arange(6), g.sensor_dof], np.ones(6))
    idx = expected_frames(data["t"], FRAME_RATE_HZ)
    assert r.frames is not None and r.frames.frame_rate_hz == FRAME_RATE_HZ
    assert np.array_equal(r.frames.t_s, data["t"][idx]) and np.array_equal(r.frames.q, data["q"][idx])


def test_summary_counts_crcs_and_compression(run):
    path, data, blocks, rec = run
    n_frames = expected_frames(data["t"], FRAME_RATE_HZ).size
    blocks_with_frames = sum(
        1 for a, b in blocks
        if np.intersect1d(np.arange(a, b), expected_frames(data["t"], FRAME_RATE_HZ)).size)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert reader.get_header().library.startswith("moms-harness")
        count = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert count == {TOPIC_GEOMETRY: 1, TOPIC_FRAMES_Q: blocks_with_frames, TOPIC_NODES: n_frames,
                         TOPIC_SCENE: n_frames, TOPIC_Y: len(blocks), TOPIC_U: len(blocks),
                         TOPIC_XHAT: len(blocks), "/impulse/u_t9_z": 1}
        assert summary.statistics.message_count == sum(count.values()) == rec.message_count
        assert summary.statistics.attachment_count == 2 and summary.statistics.metadata_count == 3
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        for chunk_index in summary.chunk_indexes:  # every chunk carries a CRC
            f.seek(chunk_index.chunk_start_offset + 1 + 8 + 8 + 8 + 8)
            assert int.from_bytes(f.read(4), "little") != 0
        # the first signal message's log_time is its first sample time in ns
        first = next(reader.iter_messages(topics=[TOPIC_Y]))
        assert first[2].log_time == 0
        logs = [m.log_time for _, _, m in reader.iter_messages(topics=[TOPIC_Y])]
        assert logs == [round(data["t"][a] * 1e9) for a, _ in blocks]


def test_independent_decoder_reads_foxglove_and_embedded_schemas(run, geometry):
    """mcap-protobuf-support decodes every channel from the schemas embedded in the file."""
    path, data, _, _ = run
    idx = expected_frames(data["t"], FRAME_RATE_HZ)
    clouds, scenes, y_blocks = [], [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic == TOPIC_NODES:
                clouds.append((message.log_time, decoded))
            elif channel.topic == TOPIC_SCENE:
                scenes.append((message.log_time, decoded))
            elif channel.topic == TOPIC_Y:
                y_blocks.append(decoded)
    assert len(clouds) == len(scenes) == idx.size
    y = np.concatenate([np.array(b.values).reshape(-1, b.width) for b in y_blocks])
    assert np.array_equal(y, data["y"])
    for k, ((t_ns, cloud), (t2_ns, scene)) in enumerate(zip(clouds, scenes)):
        t_exp = round(data["t"][idx[k]] * 1e9)
        assert t_ns == t2_ns == t_exp
        assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == t_exp
        assert [(fl.name, fl.offset) for fl in cloud.fields] == [("x", 0), ("y", 8), ("z", 16)]
        xyz = np.frombuffer(cloud.data, dtype="<f8").reshape(-1, 3)
        disp = np.zeros((geometry.n_nodes, 2))
        disp[geometry.dof_node, geometry.dof_dir] = data["q"][idx[k]]
        expected_xz = geometry.node_xy + disp
        assert np.array_equal(xyz[:, [0, 2]], expected_xz) and np.all(xyz[:, 1] == 0)
        (entity,) = scene.entities
        (line,) = entity.lines
        assert line.type == 2  # LINE_LIST
        assert list(line.indices) == geometry.bars.ravel().tolist()
        pts = np.array([[p.x, p.z] for p in line.points])
        assert np.array_equal(pts, expected_xz)


def test_foxglove_magnification_scales_only_the_foxglove_channels(tmp_path, truss, geometry):
    rng = np.random.default_rng(3)
    t = np.arange(100) * DT_S
    q = 1e-5 * rng.standard_normal((100, truss.n_dof))
    with McapRecorder(tmp_path / "m.mcap", geometry=geometry, foxglove_magnification=1e3) as rec:
        n = rec.add_truss_frames(t, q)
    assert n == expected_frames(t, 30.0).size == 3
    with open(tmp_path / "m.mcap", "rb") as f:
        cloud = next(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=[TOPIC_NODES]))[3]
    xyz = np.frombuffer(cloud.data, dtype="<f8").reshape(-1, 3)
    assert np.allclose(xyz[:, [0, 2]], geometry.node_positions(q[:1], magnification=1e3)[0], rtol=0, atol=1e-15)
    assert np.array_equal(read_recording(tmp_path / "m.mcap").frames.q, q[expected_frames(t, 30.0)])


@pytest.mark.parametrize("rate_hz", [30.0, 7.0, 1000.0, 2000.0])
def test_decimator_does_not_depend_on_blocking(rate_hz):
    rng = np.random.default_rng(11)
    t = np.arange(5000) * DT_S
    cuts = np.sort(rng.choice(np.arange(1, 5000), size=60, replace=False))
    dec, got = FrameDecimator(rate_hz), []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, 5000]):
        got.append(a + dec.select(t[a:b]))
    got = np.concatenate(got)
    assert np.array_equal(got, FrameDecimator(rate_hz).select(t))
    assert np.array_equal(got, expected_frames(t, rate_hz))
    with pytest.raises(ValueError, match="rate_hz"):
        FrameDecimator(0.0)


def test_bar_strain_is_elongation_over_length(geometry):
    """Linearized strain against the exact stretch |x_j - x_i| / L - 1.

    With |q| ~ 1e-6 m the strains are ~1e-6 and the neglected second-order term
    is below (|d_j - d_i| / L)^2 / 2 ~ 1e-11; rounding of the stretch is ~1e-16.
    """
    rng = np.random.default_rng(5)
    q = 1e-6 * rng.standard_normal((3, geometry.n_dof))
    pos = geometry.node_positions(q)
    d = pos[:, geometry.bars[:, 1]] - pos[:, geometry.bars[:, 0]]
    exact = np.hypot(d[..., 0], d[..., 1]) / geometry.bar_length_m - 1.0
    assert np.abs(exact).max() > 1e-6
    assert np.allclose(geometry.bar_strain(q), exact, rtol=0, atol=2e-11)


def test_never_overwrites(tmp_path, geometry):
    path = tmp_path / "a.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(RecordingExistsError, match="a.mcap") as info:
        McapRecorder(path, geometry=geometry)
    assert isinstance(info.value, FileExistsError) and isinstance(info.value, ValueError)
    assert path.read_bytes() == b"precious"
    with pytest.raises(RecordingError, match="cannot create"):
        McapRecorder(tmp_path / "no_dir" / "b.mcap", geometry=geometry)


def test_partial_names():
    assert partial_path("runs/a/case.mcap") == Path("runs/a/case.partial.mcap")
    assert partial_path(Path("v.rrd")) == Path("v.partial.rrd")
    assert is_partial_path("case.partial.mcap") and not is_partial_path("case.mcap")
    assert final_path("runs/case.partial.mcap") == Path("runs/case.mcap")
    with pytest.raises(ValueError, match="not a partial name"):
        final_path("case.mcap")


def test_recorder_writes_the_partial_name_until_closed(tmp_path, geometry, truss):
    path = tmp_path / "p.mcap"
    t = np.arange(10) * DT_S
    with McapRecorder(path, geometry=geometry) as rec:
        assert rec.partial_path == tmp_path / "p.partial.mcap"
        rec.add_signal_block(TOPIC_Y, t, np.ones((10, 6)), names=truss.sensor_names, units="m/s")
        assert [p.name for p in tmp_path.iterdir()] == ["p.partial.mcap"]
        with pytest.raises(RecordingError, match="p.partial.mcap: partial recording.*harness recover"):
            read_recording(rec.partial_path)
    assert [p.name for p in tmp_path.iterdir()] == ["p.mcap"]
    assert np.array_equal(read_recording(path).signals[TOPIC_Y].values, np.ones((10, 6)))
    os.replace(path, rec.partial_path)  # a finished file under a partial name is still refused, by its name
    with pytest.raises(RecordingError, match="p.partial.mcap: partial recording .its name marks"):
        read_recording(rec.partial_path)


def test_refuses_when_a_partial_file_exists(tmp_path, geometry):
    partial = tmp_path / "a.partial.mcap"
    partial.write_bytes(b"unfinished")
    with pytest.raises(RecordingExistsError, match="a.partial.mcap exists.*harness recover") as info:
        McapRecorder(tmp_path / "a.mcap", geometry=geometry)
    assert isinstance(info.value, FileExistsError)
    assert partial.read_bytes() == b"unfinished" and not (tmp_path / "a.mcap").exists()
    with pytest.raises(RecordingError, match=r"must not end in \.partial\.mcap"):
        McapRecorder(tmp_path / "b.partial.mcap", geometry=geometry)
    assert [p.name for p in tmp_path.iterdir()] == ["a.partial.mcap"]


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_exception_inside_with_renames_a_finished_file(tmp_path, geometry, truss, exc):
    path = tmp_path / "e.mcap"
    t = np.arange(10) * DT_S
    with pytest.raises(exc), McapRecorder(path, geometry=geometry) as rec:
        rec.add_signal_block(TOPIC_Y, t, np.full((10, 6), 2.0), names=truss.sensor_names, units="m/s")
        raise exc("stop")
    assert [p.name for p in tmp_path.iterdir()] == ["e.mcap"]
    assert np.array_equal(read_recording(path).signals[TOPIC_Y].values, np.full((10, 6), 2.0))


def test_failed_finish_leaves_only_the_partial_file(tmp_path, geometry):
    """No footer, no rename: the file stays partial (and its first chunk, the geometry, is recoverable)."""
    rec = McapRecorder(tmp_path / "f.mcap", geometry=geometry)

    def disk_full():
        raise OSError(errno.ENOSPC, "No space left on device")

    rec._writer.finish = disk_full
    with pytest.raises(OSError, match="No space"):
        rec.close()
    assert rec.closed and [p.name for p in tmp_path.iterdir()] == ["f.partial.mcap"]
    report = recover_mcap(rec.partial_path, tmp_path / "f.mcap")
    assert report.topics == {TOPIC_GEOMETRY: 1} and read_recording(tmp_path / "f.mcap").geometry.n_dof == 36


def test_bad_inputs_raise_valueerror_naming_the_value(tmp_path, truss, geometry):
    with pytest.raises(ValueError, match="metadata 'run'"):
        McapRecorder(tmp_path / "m.mcap", geometry=geometry, metadata={"run": {"seed": 7}})
    assert list(tmp_path.iterdir()) == []  # checked before the file is created
    t = np.arange(10) * DT_S
    with McapRecorder(tmp_path / "ok.mcap", geometry=geometry) as rec:
        rec.add_signal_block(TOPIC_Y, t, np.zeros((10, 6)), names=truss.sensor_names, units="m/s")
        with pytest.raises(ValueError, match="not after the previous block"):
            rec.add_signal_block(TOPIC_Y, t, np.zeros((10, 6)), names=truss.sensor_names, units="m/s")
        with pytest.raises(ValueError, match="strictly increasing"):
            rec.add_signal_block(TOPIC_U, t[::-1], np.zeros((10, 3)), names=truss.actuator_names, units="N")
        with pytest.raises(ValueError, match=r"shape \(10, 5\)"):
            rec.add_truss_frames(t, np.zeros((10, 5)))
        with pytest.raises(ValueError, match="differ from the first"):
            rec.add_signal_block(TOPIC_Y, t + 1, np.zeros((10, 6)), names=truss.sensor_names, units="m")
        with pytest.raises(ValueError, match="reserved"):
            rec.add_signal_block("/truss/y", t, np.zeros((10, 6)), names=truss.sensor_names, units="m/s")
        with pytest.raises(ValueError, match="'bad topic'"):
            rec.add_signal_block("bad topic", t, np.zeros((10, 6)), names=truss.sensor_names, units="m/s")
        with pytest.raises(ValueError, match=FORMAT_METADATA):
            rec.add_metadata(FORMAT_METADATA, {"format": "spoof"})
        with pytest.raises(ValueError, match="attachment name 'a'"):
            rec.add_attachment("a", b"1", "text/plain")
            rec.add_attachment("a", b"2", "text/plain")
    assert read_recording(tmp_path / "ok.mcap").signals[TOPIC_Y].t_s.size == 10


# --------------------------------------------------------------------------- bad files


def test_missing_file(tmp_path):
    with pytest.raises(RecordingError, match="nope.mcap: no such file"):
        read_recording(tmp_path / "nope.mcap")


def test_not_mcap_and_foreign_mcap(tmp_path):
    (tmp_path / "text.mcap").write_text("hello")
    with pytest.raises(RecordingError, match="text.mcap: not an MCAP file"):
        read_recording(tmp_path / "text.mcap")
    with open(tmp_path / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start(library="someone-else")
        sid = w.register_schema(name="X", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/x", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, publish_time=0, data=json.dumps({"a": 1}).encode())
        w.finish()
    with pytest.raises(RecordingError, match="foreign.mcap: not a moms-harness recording.*someone-else"):
        read_recording(tmp_path / "foreign.mcap")


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.999, 40])
def test_truncated_file_is_partial(run, tmp_path, keep):
    """No footer: one line saying the file is partial and naming the recover command."""
    raw = run[0].read_bytes()
    n = int(len(raw) * keep) if keep < 1 else keep
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[:n])
    with pytest.raises(RecordingError, match="cut.mcap: partial recording") as info:
        read_recording(cut)
    assert str(info.value).count("\n") == 0
    assert f"harness recover {cut} {tmp_path / 'cut.recovered.mcap'}" in str(info.value)


def test_truncated_with_magic_appended_is_partial(run, tmp_path):
    """The closing magic alone is not a footer: the file is still partial."""
    raw = run[0].read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(raw[: len(raw) // 2] + raw[-8:])
    with pytest.raises(RecordingError, match="bad.mcap: partial recording"):
        read_recording(bad)


def test_truncated_with_footer_appended_is_corrupt(run, tmp_path):
    """A cut file that still ends in a footer record and the magic must fail on its records, not pass."""
    raw = run[0].read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(raw[: len(raw) // 2] + raw[-(9 + 20 + 8):])
    with pytest.raises(RecordingError, match="bad.mcap: corrupt"):
        read_recording(bad)


@pytest.mark.parametrize("where", ["chunk", "attachment", "summary"])
def test_flipped_byte_is_detected(run, tmp_path, where):
    path = run[0]
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if where == "chunk":  # inside the compressed records of a middle chunk
        ci = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
        pos = ci.chunk_start_offset + ci.chunk_length - 20
    elif where == "attachment":  # last byte of the TOML text
        ai = next(a for a in summary.attachment_indexes if a.name == "config.toml")
        pos = ai.offset + ai.length - 4 - 2
        assert raw[pos:pos + 1] == b"9"
    else:  # a byte of the summary section (Footer: opcode, length, summary_start, ...)
        footer = len(raw) - 8 - (1 + 8 + 8 + 8 + 4)
        pos = int.from_bytes(raw[footer + 9:footer + 17], "little") + 10
    raw[pos] ^= 0x5A
    bad = tmp_path / f"flip_{where}.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(RecordingError, match=f"flip_{where}.mcap: corrupt"):
        read_recording(bad)


# --------------------------------------------------------------------------- interrupts


CHILD = textwrap.dedent("""
    import sys, numpy as np
    from harness.cancel import Cancelled, signals_cancel
    from harness.io.mcap_schema import TOPIC_Y
    from harness.io.mcap_writer import McapRecorder
    from harness.sim.truss import TrussGeometry
    from harness.sim.truss import build_truss
    truss = build_truss()
    path, n_block = sys.argv[1], int(sys.argv[2])
    rng = np.random.default_rng(99)
    try:
        with signals_cancel() as token, McapRecorder(path, geometry=TrussGeometry.from_truss(truss)) as rec:
            k = 0
            while True:
                t = (k * n_block + np.arange(n_block)) * 1e-3
                q = 1e-4 * rng.standard_normal((n_block, truss.n_dof))
                rec.add_signal_block(TOPIC_Y, t, q[:, :6], names=truss.sensor_names, units="m/s")
                rec.add_truss_frames(t, q)
                k += 1
                print(k, flush=True)
                token.check()  # between blocks, as the simulation loops do
    except Cancelled:
        sys.exit(3)
""")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_cancelled_run_leaves_a_finished_file_of_whole_blocks(tmp_path, signum):
    """A real child process recording inside ``signals_cancel`` gets a signal mid-run (most likely inside a
    write: the blocks are big). The write is not cut: the child finishes the block, stops at its next check,
    and its file is finished, holding exactly the blocks it reported, each with all its frames."""
    path = tmp_path / "interrupted.mcap"
    n_block = 2000  # big blocks: most of the time is spent inside writes
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(n_block)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                            # a background shell's job inherits SIGINT ignored, which signals_cancel respects
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    reported = 0
    deadline = time.monotonic() + 30
    while reported < 5 and time.monotonic() < deadline:
        reported = int(proc.stdout.readline())
    proc.send_signal(signum)
    proc.wait(timeout=30)
    out, err = proc.stdout.read(), proc.stderr.read()  # not communicate(): it misses lines readline() read ahead
    reported = max([reported] + [int(s) for s in out.split()])
    assert proc.returncode == 3, err  # the with block was left by Cancelled
    assert err.splitlines() == [f"harness: {signal.Signals(signum).name}: cancelling after the current block "
                                "(signal again to abort)"]
    r = read_recording(path)
    y = r.signals[TOPIC_Y]
    assert y.n_blocks == reported  # every reported block, and none cut short
    assert np.array_equal(y.t_s, np.arange(y.n_blocks * n_block) * 1e-3)
    rng = np.random.default_rng(99)  # the child's data, regenerated
    q = np.concatenate([1e-4 * rng.standard_normal((n_block, 36)) for _ in range(y.n_blocks)])
    assert np.array_equal(y.values, q[:, :6])
    frames = expected_frames(y.t_s, 30.0)  # all frames of every block
    assert np.array_equal(r.frames.t_s, y.t_s[frames])
    assert np.array_equal(r.frames.q, q[frames])


def test_recorder_installs_no_signal_handlers(tmp_path, geometry):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with McapRecorder(tmp_path / "h.mcap", geometry=geometry):
        assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_cancelled_with_block_finishes_the_file(tmp_path, geometry):
    token = CancelToken()
    token.cancel(signal.SIGTERM)
    with pytest.raises(Cancelled), McapRecorder(tmp_path / "c.mcap", geometry=geometry):
        token.check()
    assert read_recording(tmp_path / "c.mcap").message_count == 1  # the geometry


def test_sigterm_during_a_write_inside_signals_cancel_only_sets_the_token(tmp_path, geometry, truss):
    """A real SIGTERM sent while an attachment is being written: nothing is raised, the write completes, the
    recorder keeps working, and the loop's next check ends the with block with a finished, valid file."""

    class InterruptingBytes(bytearray):
        def __bytes__(self):  # called by the recorder inside the write
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)  # the handler has run by now; an exception from it would surface here
            return b"complete"

    path = tmp_path / "during.mcap"
    t = np.arange(10) * DT_S
    with pytest.raises(Cancelled, match="SIGTERM"), signals_cancel() as token, \
            McapRecorder(path, geometry=geometry) as rec:
        rec.add_attachment("a.bin", InterruptingBytes(b"x"), "application/octet-stream")
        assert token.requested
        rec.add_signal_block(TOPIC_Y, t, np.ones((10, 6)), names=truss.sensor_names, units="m/s")
        token.check()
        raise AssertionError("check() must end the with block")
    r = read_recording(path)
    assert r.attachments == {"a.bin": b"complete"}
    assert np.array_equal(r.signals[TOPIC_Y].values, np.ones((10, 6)))
