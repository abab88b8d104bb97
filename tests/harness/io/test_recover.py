"""Crash consistency: a killed recorder leaves only a ``.partial.mcap``; ``recover_mcap`` keeps its complete chunks.

Oracles: a clean run of the same child (same data, same writer) gives a reference file; the killed
child's partial file must be a byte prefix of it, and a chunk of the reference is complete in the
partial file when it ends within the partial file's length (chunk offsets and per-chunk message counts
come from the reference's summary and MessageIndex records, not from the recovery code). The recovered
messages must equal, topic by topic, the first messages of the reference, and be exactly the messages of
those complete chunks, less a frame block cut at the last one (``/truss/q`` and its Foxglove frames).
"""

from __future__ import annotations

import io
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import MessageIndex
from mcap.writer import Writer

from harness.cli import recover_main
from harness.io.mcap_reader import read_recording
from harness.io.mcap_recovery import recover_mcap
from harness.io.mcap_schema import (
    RECOVERY_METADATA,
    TOPIC_FRAMES_Q,
    TOPIC_GEOMETRY,
    TOPIC_NODES,
    TOPIC_SCENE,
    TOPIC_U,
    TOPIC_Y,
    RecordingError,
    RecordingExistsError,
)
from harness.io.mcap_writer import McapRecorder
from harness.io.partial_files import partial_path
from harness.io.viewer import rerun_binary
from harness.sim.truss import TrussGeometry

REPO = Path(__file__).resolve().parents[3]
#: The harness's own lookup (bundled with rerun-sdk, a dependency): found without an activated venv.
RERUN = rerun_binary()
#: Child's block: 50 samples at 1 kHz (1 or 2 truss frames at 30 Hz); ~8 kB of messages.
N_BLOCK = 50
#: Small chunks (16 KiB uncompressed, about 2 blocks) so that 30 blocks span many chunk boundaries.
CHUNK_B = 16 * 1024
#: Blocks the child must report before it is killed.
KILL_AFTER = 30

CHILD = textwrap.dedent("""
    import sys, numpy as np
    from harness.io.mcap_schema import TOPIC_U, TOPIC_Y
    from harness.io.mcap_writer import McapRecorder
    from harness.sim.truss import TrussGeometry
    from harness.sim.truss import build_truss
    truss = build_truss()
    path, n_block, chunk_b, limit = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    rng = np.random.default_rng(2024)
    with McapRecorder(path, geometry=TrussGeometry.from_truss(truss), chunk_size_b=chunk_b,
                      metadata={"run": {"seed": "2024"}}) as rec:
        k = 0
        while limit < 0 or k < limit:  # limit < 0: until killed
            t = (k * n_block + np.arange(n_block)) * 1e-3
            q = 1e-4 * rng.standard_normal((n_block, truss.n_dof))
            rec.add_signal_block(TOPIC_Y, t, q[:, :6], names=truss.sensor_names, units="m/s")
            rec.add_signal_block(TOPIC_U, t, rng.standard_normal((n_block, 3)), names=truss.actuator_names,
                                 units="N")
            rec.add_truss_frames(t, q)
            k += 1
            print(k, flush=True)  # block k handed over
""")


def start_child(path: Path, limit: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(N_BLOCK), str(CHUNK_B), str(limit)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})


def chunk_layout(path: Path) -> list[tuple[int, dict[str, int]]]:
    """(end offset, messages per topic) of every chunk of a finished file, in file order."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            counts = {}
            for cid, offset in ci.message_index_offsets.items():
                f.seek(offset + 1 + 8)  # opcode, length
                counts[summary.channels[cid].topic] = len(MessageIndex.read(ReadDataStream(f)).records)
            out.append((ci.chunk_start_offset + ci.chunk_length, counts))
    return out


def messages_in_file_order(path: Path) -> list[tuple[str, int, int, bytes]]:
    """(topic, sequence, log_time, data) of every message, in file order."""
    with open(path, "rb") as f:
        return [(c.topic, m.sequence, m.log_time, m.data)
                for _, c, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)]


def expected_recovery(reference: Path, cut_b: int) -> tuple[list, int, int]:
    """The reference messages a cut at ``cut_b`` bytes must recover, the complete chunks and the dropped count.

    Complete chunks end at or before ``cut_b``; their messages are the first ones in file order.
    If those end inside a frame block (fewer Foxglove frames than ``/truss/q`` frames), the last
    ``/truss/q`` message and the Foxglove messages after it are dropped.
    """
    layout = chunk_layout(reference)
    complete = [counts for end, counts in layout if end <= cut_b]
    n = sum(sum(c.values()) for c in complete)
    msgs = messages_in_file_order(reference)[:n]
    from harness.io.mcap_schema import SignalBlockMsg  # the q block's frame count (protobuf decoding only)

    n_q = sum(len(SignalBlockMsg.FromString(m[3]).t_s) for m in msgs if m[0] == TOPIC_FRAMES_Q)
    n_nodes = sum(m[0] == TOPIC_NODES for m in msgs)
    if n_q == n_nodes == sum(m[0] == TOPIC_SCENE for m in msgs):
        return msgs, len(complete), 0
    last = max(i for i, m in enumerate(msgs) if m[0] == TOPIC_FRAMES_Q)
    kept = [m for i, m in enumerate(msgs) if i < last or (i > last and m[0] not in (TOPIC_NODES, TOPIC_SCENE))]
    return kept, len(complete), len(msgs) - len(kept)


def by_topic(msgs) -> dict[str, list]:
    out: dict[str, list] = {}
    for m in msgs:
        out.setdefault(m[0], []).append(m)
    return out


def rerun_mcap_check(path: Path) -> None:
    out = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert out.returncode == 0, (out.stdout, out.stderr)


# --------------------------------------------------------------------------- the kill test


@pytest.mark.parametrize("delay_s", [0.0, 0.02])  # kill at once, or while the child runs on (tens of blocks)
def test_sigkilled_run_leaves_a_partial_file_that_recovers_its_complete_chunks(tmp_path, delay_s):
    run_dir = tmp_path / "killed"
    run_dir.mkdir()
    final = run_dir / "run.mcap"
    proc = start_child(final, -1)
    printed = 0
    deadline = time.monotonic() + 60
    try:
        while printed < KILL_AFTER and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
            printed = int(line)
        time.sleep(delay_s)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        # read(), not communicate(): readline() may have read lines ahead into proc.stdout's buffer, which
        # communicate() does not see (it reads the pipe's descriptor); a loaded machine lost blocks that way
        out, err = proc.stdout.read(), proc.stderr.read()
    assert proc.returncode == -signal.SIGKILL, err
    printed = max([printed] + [int(s) for s in out.split()])  # lines read ahead or still in the pipe
    assert printed >= KILL_AFTER

    partial = partial_path(final)
    assert sorted(p.name for p in run_dir.iterdir()) == ["run.partial.mcap"]  # never a final name
    raw = partial.read_bytes()

    with pytest.raises(RecordingError, match="run.partial.mcap: partial recording") as info:
        read_recording(partial)
    assert "\n" not in str(info.value) and f"harness recover {partial} {final}" in str(info.value)

    # the same child run to completion: the reference the partial file must be a prefix of
    ref = tmp_path / "reference.mcap"
    done = start_child(ref, printed + 5)
    _, err = done.communicate(timeout=60)
    assert done.returncode == 0, err
    ref_raw = ref.read_bytes()
    assert raw == ref_raw[: len(raw)]

    report = recover_mcap(partial, final)
    assert partial.read_bytes() == raw  # the source is never changed
    assert sorted(p.name for p in run_dir.iterdir()) == ["run.mcap", "run.partial.mcap"]

    expected, n_chunks, dropped = expected_recovery(ref, len(raw))
    assert report.chunks_recovered == n_chunks and report.messages_dropped == dropped
    assert report.messages_recovered == len(expected) and report.file_size_b == len(raw)
    assert report.bytes_read_b <= len(raw) and not report.finished
    assert messages_in_file_order(final) == expected  # exactly a prefix, in order, values equal
    got = by_topic(expected)
    assert report.topics == {t: len(m) for t, m in got.items()}
    reference = by_topic(messages_in_file_order(ref))
    for topic, msgs in got.items():
        assert msgs == reference[topic][: len(msgs)], topic

    r, r_ref = read_recording(final), read_recording(ref)
    n_y = r.signals[TOPIC_Y].n_blocks
    y_per_chunk = max(counts.get(TOPIC_Y, 0) for _, counts in chunk_layout(ref))
    # at least every block reported before the last ~chunk; at most one unreported block (handed over, then killed)
    assert printed - y_per_chunk - 1 <= n_y <= printed + 1
    for topic in (TOPIC_Y, TOPIC_U):
        s, s_ref = r.signals[topic], r_ref.signals[topic]
        n = s.t_s.size
        assert np.array_equal(s.t_s, s_ref.t_s[:n]) and np.array_equal(s.values, s_ref.values[:n])
    n_frames = r.frames.t_s.size
    assert np.array_equal(r.frames.t_s, r_ref.frames.t_s[:n_frames])
    assert np.array_equal(r.frames.q, r_ref.frames.q[:n_frames])
    assert r.metadata["run"] == {"seed": "2024"}
    assert r.metadata[RECOVERY_METADATA]["messages_recovered"] == str(report.messages_recovered)
    rerun_mcap_check(final)
    # the numbers of this run (shown with -s or on failure); messages handed over: the geometry and every
    # message of the reported blocks
    written = sum(m[0] == TOPIC_GEOMETRY or m[2] < printed * N_BLOCK * 1_000_000 for m in messages_in_file_order(ref))
    print(f"\n[kill test, delay {delay_s} s] {printed} blocks reported = {written} messages handed over; "
          f"partial file {len(raw)} B; recovered {report.messages_recovered} messages ({n_y} y blocks) from "
          f"{report.chunks_recovered} chunks, {report.messages_dropped} dropped; lost: {report.lost}")


# --------------------------------------------------------------------------- cuts of a finished file


@pytest.fixture(scope="module")
def reference(tmp_path_factory, truss):
    """A finished recording with many frames per block (frame blocks often span chunk boundaries),
    metadata and attachments written between blocks."""
    path = tmp_path_factory.mktemp("ref") / "ref.mcap"
    rng = np.random.default_rng(5)
    with McapRecorder(path, geometry=TrussGeometry.from_truss(truss), chunk_size_b=8 * 1024, frame_rate_hz=400.0,
                      metadata={"run": {"seed": "5"}}) as rec:
        for k in range(40):
            t = (k * 20 + np.arange(20)) * 1e-3
            q = 1e-4 * rng.standard_normal((20, truss.n_dof))
            rec.add_signal_block(TOPIC_Y, t, q[:, :6], names=truss.sensor_names, units="m/s")
            rec.add_truss_frames(t, q)
            if k == 10:
                rec.add_attachment("notes.txt", b"after block 10", "text/plain")
                rec.add_metadata("midway", {"block": "10"})
    return path


def test_every_cut_recovers_exactly_the_complete_chunks(reference, tmp_path):
    raw = reference.read_bytes()
    layout = chunk_layout(reference)
    assert len(layout) > 20
    ends = [end for end, _ in layout]
    with open(reference, "rb") as f:
        summary = make_reader(f).get_summary()
    # a metadata record or attachment is recovered when it is whole: it ends at or before the cut
    record_ends = {m.name: m.offset + m.length for m in summary.metadata_indexes}
    record_ends |= {a.name: a.offset + a.length for a in summary.attachment_indexes}
    assert set(record_ends) == {"moms_harness.format", "run", "midway", "notes.txt"}
    cuts = sorted({c for e in [*ends, *record_ends.values()] for c in (e - 1, e, e + 12)})
    dropped_any = False
    for i, cut in enumerate(cuts):
        partial = tmp_path / f"c{i}.partial.mcap"
        partial.write_bytes(raw[:cut])
        if cut < ends[0]:  # the first chunk holds the geometry
            with pytest.raises(RecordingError, match="nothing to recover: no complete chunk"):
                recover_mcap(partial, tmp_path / f"c{i}.mcap")
            continue
        report = recover_mcap(partial, tmp_path / f"c{i}.mcap")
        expected, n_chunks, dropped = expected_recovery(reference, cut)
        got = messages_in_file_order(tmp_path / f"c{i}.mcap")
        assert got == expected, cut
        assert (report.chunks_recovered, report.messages_dropped) == (n_chunks, dropped), cut
        r = read_recording(tmp_path / f"c{i}.mcap")
        assert ("notes.txt" in r.attachments) == (cut >= record_ends["notes.txt"]), cut
        for name in ("run", "midway"):
            assert (name in r.metadata) == (cut >= record_ends[name]), (cut, name)
        assert r.message_count == len(expected)
        dropped_any |= dropped > 0
        if cut in ends:  # a cut at a chunk end: the next record (a MessageIndex) is missing
            assert report.lost.startswith("nothing cut") or "MessageIndex" in report.lost or "Metadata" in report.lost
    assert dropped_any, "no cut fell inside a frame block: the test data do not exercise the trimming"


def test_cut_inside_a_chunk_is_reported_with_its_offset(reference, tmp_path):
    raw = reference.read_bytes()
    layout = chunk_layout(reference)
    with open(reference, "rb") as f:
        ci = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[5]
    cut = ci.chunk_start_offset + ci.chunk_length // 2
    partial = tmp_path / "mid.partial.mcap"
    partial.write_bytes(raw[:cut])
    report = recover_mcap(partial, tmp_path / "mid.mcap")
    assert report.lost.startswith(f"a truncated Chunk record at byte {ci.chunk_start_offset}: {ci.chunk_length} "
                                  f"bytes declared, {cut - ci.chunk_start_offset} in the file")
    assert report.bytes_read_b == ci.chunk_start_offset and report.file_size_b == cut
    assert report.chunks_recovered == 5 == sum(end <= cut for end, _ in layout)
    assert "truncated Chunk record" in report.describe()


def test_corrupt_chunk_stops_the_recovery_there(reference, tmp_path):
    """A flipped byte inside a complete chunk: its CRC fails; it and everything after are not used."""
    raw = bytearray(reference.read_bytes())
    with open(reference, "rb") as f:
        ci = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[7]
    raw[ci.chunk_start_offset + ci.chunk_length - 20] ^= 0x5A
    partial = tmp_path / "flip.partial.mcap"
    partial.write_bytes(bytes(raw[: len(raw) - 100]))
    report = recover_mcap(partial, tmp_path / "flip.mcap")
    assert report.lost.startswith(f"a corrupt Chunk record at byte {ci.chunk_start_offset}")
    assert report.chunks_recovered == 7 and report.bytes_read_b == ci.chunk_start_offset
    expected, _, _ = expected_recovery(reference, ci.chunk_start_offset)
    assert messages_in_file_order(tmp_path / "flip.mcap") == expected


def test_zeros_after_the_last_record_are_not_records(reference, tmp_path):
    """A power cut can leave the file's tail as zeros (allocated, never written): reading stops there."""
    raw = reference.read_bytes()
    end = chunk_layout(reference)[3][0]
    partial = tmp_path / "z.partial.mcap"
    partial.write_bytes(raw[:end] + bytes(4096))
    report = recover_mcap(partial, tmp_path / "z.mcap")
    assert report.chunks_recovered == 4 and "unexpected" in report.lost
    assert messages_in_file_order(tmp_path / "z.mcap") == expected_recovery(reference, end)[0]


def test_recovering_a_finished_file_copies_it(reference, tmp_path):
    shutil.copy(reference, tmp_path / "whole.partial.mcap")
    report = recover_mcap(tmp_path / "whole.partial.mcap", tmp_path / "whole.mcap")
    assert report.finished and report.messages_dropped == 0 and report.lost.startswith("nothing")
    assert messages_in_file_order(tmp_path / "whole.mcap") == messages_in_file_order(reference)
    r, r_ref = read_recording(tmp_path / "whole.mcap"), read_recording(reference)
    assert r.attachments == r_ref.attachments and r.library == r_ref.library
    assert {k: v for k, v in r.metadata.items() if k != RECOVERY_METADATA} == r_ref.metadata
    rerun_mcap_check(tmp_path / "whole.mcap")


# --------------------------------------------------------------------------- refusals and the CLI entry


def test_recover_refuses_to_overwrite_and_bad_sources(reference, tmp_path, truss):
    raw = reference.read_bytes()
    src = tmp_path / "a.partial.mcap"
    src.write_bytes(raw[: len(raw) // 2])
    (tmp_path / "taken.mcap").write_bytes(b"keep")
    with pytest.raises(RecordingExistsError, match="taken.mcap: file exists"):
        recover_mcap(src, tmp_path / "taken.mcap")
    assert (tmp_path / "taken.mcap").read_bytes() == b"keep"
    with pytest.raises(RecordingError, match="needs a final name"):
        recover_mcap(src, tmp_path / "b.partial.mcap")
    (tmp_path / "live.partial.mcap").write_bytes(b"a recorder may be writing this")
    with pytest.raises(RecordingExistsError, match="live.partial.mcap exists"):
        recover_mcap(src, tmp_path / "live.mcap")
    with pytest.raises(RecordingError, match="nope.partial.mcap: no such file"):
        recover_mcap(tmp_path / "nope.partial.mcap", tmp_path / "nope.mcap")
    (tmp_path / "short.partial.mcap").write_bytes(raw[:200])
    with pytest.raises(RecordingError, match="nothing to recover"):
        recover_mcap(tmp_path / "short.partial.mcap", tmp_path / "short.mcap")
    (tmp_path / "text.partial.mcap").write_text("hello")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover_mcap(tmp_path / "text.partial.mcap", tmp_path / "text.mcap")
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(library="someone-else")
    sid = w.register_schema(name="X", encoding="jsonschema", data=b"{}")
    w.add_message(channel_id=w.register_channel(topic="/x", message_encoding="json", schema_id=sid), log_time=0,
                  publish_time=0, data=b"{}")
    w.finish()
    (tmp_path / "foreign.partial.mcap").write_bytes(buf.getvalue())
    with pytest.raises(RecordingError, match="not a moms-harness recording.*someone-else"):
        recover_mcap(tmp_path / "foreign.partial.mcap", tmp_path / "foreign.mcap")
    for name in ("short", "text", "foreign", "nope", "live"):  # nothing left behind by a refusal
        assert not (tmp_path / f"{name}.mcap").exists()
        assert not (tmp_path / f"{name}.recovered.partial.mcap").exists()


def test_recover_main_prints_the_report_or_one_error_line(reference, tmp_path, capsys):
    raw = reference.read_bytes()
    (tmp_path / "r.partial.mcap").write_bytes(raw[: len(raw) // 3])
    assert recover_main(tmp_path / "r.partial.mcap", tmp_path / "r.mcap") == 0
    out = capsys.readouterr().out
    assert out.startswith(f"recovered {tmp_path / 'r.mcap'} from {tmp_path / 'r.partial.mcap'}")
    assert "lost: a truncated" in out
    assert recover_main(tmp_path / "r.partial.mcap", tmp_path / "r.mcap") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("harness: error: ") and "file exists" in err[0]
