"""Recovering a killed writer's partial MCAP record: ``recover_mcap`` (``harness recover``).

An MCAP file is the magic, then records, each
``opcode (1 byte) | length (8 bytes, little endian) | body``. The data section
here is a Header, metadata and attachment records (written at once), and Chunk
records, each followed by its MessageIndex records; summary and Footer come
only from ``finish``. Messages (and the schema and channel records registered
with them) are collected in memory until the chunk holds ``chunk_size_b``
uncompressed bytes, then written as one zstd-compressed Chunk record whose
header carries the CRC32 of the uncompressed records. The recorder
(``harness.io.mcap_writer``) writes a first chunk at once (schemas, the fixed
channels, the geometry), so any file that got past its constructor can be
recovered. A killed writer leaves whole records followed by at most one cut record
(usually the Chunk being written, or its MessageIndex records), and loses the chunk
it was still filling in memory (and what sat in the file object's 8 KiB buffer: the
file on disk is always a byte prefix of what the writer wrote).

Recovery frames the records itself (opcode and declared length, checked against
the bytes in the file), parses each with mcap's ``StreamReader``, checks every
chunk's CRC (and every attachment's), keeps header, schemas, channels, metadata,
attachments and the messages of every complete chunk, and stops at the first
record that is cut, corrupt or not a data-section record. Metadata records have
no CRC of their own (only the data-section CRC in DataEnd, which a partial file
lacks): one that still parses after damage cannot be detected. The last chunk
is lost, whether it was cut while being written (a cut chunk can be neither
decompressed nor checked) or was still being filled in memory: every message
after the last complete chunk, about one chunk's worth at most
(``chunk_size_b`` uncompressed plus the message that filled it; about 2 s of a
closed-loop run at ``DEFAULT_CHUNK_SIZE_B``). A frame block (``/truss/q`` and its
Foxglove frames) cut at a chunk end is dropped whole, so the result passes
``read_recording``. The result is written like a recording (same writer settings,
the source's header strings, its format record, plus a ``RECOVERY_METADATA``
record) to a partial name, read back completely, and only then renamed to its final
name.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Header, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from harness.io.mcap_reader import read_path
from harness.io.mcap_schema import (
    DATA_OPCODES, DEFAULT_CHUNK_SIZE_B, FORMAT_METADATA, FORMAT_NAME, MCAP_MAGIC, RECORD_HEAD_B, RECOVERY_METADATA,
    TOPIC_FRAMES_Q, TOPIC_GEOMETRY, TOPIC_NODES, TOPIC_SCENE, RecordingError, RecordingExistsError, SignalBlockMsg)
from harness.io.mcap_writer import start_writer
from harness.io.partial_files import PARTIAL_INFIX, is_partial_path, partial_exists_error, partial_path, rename_finished


@dataclass(frozen=True, eq=False)
class RecoveryReport:
    """What ``recover_mcap`` kept of a partial recording, and what was lost.

    Attributes
    ----------
    source : the partial file that was read.
    out : the recovered recording that was written.
    file_size_b : size of ``source``, bytes.
    bytes_read_b : length of the prefix of ``source`` made of whole, valid records,
        bytes (``file_size_b - bytes_read_b`` bytes were not used).
    chunks_recovered : complete chunks (declared length present, CRC correct) read.
    messages_recovered : messages written to ``out``.
    topics : messages per topic in ``out``.
    metadata_recovered : metadata records copied (the format record included).
    attachments_recovered : attachments copied.
    messages_dropped : messages of complete chunks left out to keep ``out``
        consistent: the ``/truss/q`` block and Foxglove frames of one frame block cut
        at the end of the last complete chunk.
    finished : ``source`` had a whole data section (a DataEnd record): nothing was lost.
    lost : where reading stopped and why, one line.
    """

    source: Path
    out: Path
    file_size_b: int
    bytes_read_b: int
    chunks_recovered: int
    messages_recovered: int
    topics: dict[str, int]
    metadata_recovered: int
    attachments_recovered: int
    messages_dropped: int
    finished: bool
    lost: str

    def describe(self) -> str:
        """Several lines for a person: what was recovered, what was lost."""
        topics = ", ".join(f"{t} {n}" for t, n in sorted(self.topics.items()))
        lines = [f"recovered {self.out} from {self.source}",
                 f"  read {self.bytes_read_b} of {self.file_size_b} bytes: {self.chunks_recovered} complete chunks, "
                 f"{self.messages_recovered} messages, {self.metadata_recovered} metadata records, "
                 f"{self.attachments_recovered} attachments",
                 f"  messages per topic: {topics}",
                 f"  lost: {self.lost}"]
        if self.messages_dropped:
            lines.append(f"  dropped {self.messages_dropped} messages of a truss-frame block cut at the last "
                         "complete chunk")
        return "\n".join(lines)


@dataclass(frozen=True, eq=False)
class _Scan:
    """The valid prefix of a partial file: its records in file order, chunks expanded."""

    header: Header
    records: list[Schema | Channel | Message | Metadata | Attachment]
    chunks: int
    bytes_read_b: int
    file_size_b: int
    finished: bool
    lost: str


def _record_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.title().replace("_", "")
    except ValueError:
        return f"unknown (opcode {opcode:#04x})"


def _scan_partial(path: Path) -> _Scan:
    """Frame the records of ``path`` one by one and keep the valid prefix (module docstring, recovery)."""
    in_memory = "; the messages its writer still held (the chunk being filled) never reached the file"
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at the start)")
        reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=False, record_size_limit=None)
        records_iter = reader.records
        header: Header | None = None
        kept: list[Any] = []
        chunks, end, finished, lost = 0, len(MCAP_MAGIC), False, ""
        while True:
            f.seek(end)
            head = f.read(RECORD_HEAD_B)
            if not head:
                lost = f"nothing cut: the file ends at byte {end}, between two records{in_memory}"
                break
            if len(head) < RECORD_HEAD_B:
                lost = f"a record cut in its first {len(head)} bytes at byte {end}{in_memory}"
                break
            opcode, length = head[0], int.from_bytes(head[1:], "little")
            name = _record_name(opcode)
            record_end = end + RECORD_HEAD_B + length
            if opcode not in DATA_OPCODES or (opcode == Opcode.HEADER) != (header is None):
                lost = (f"an unexpected {name} record at byte {end} (not part of a recording's data section: "
                        f"damage, e.g. zeros a power cut left){in_memory}")
                break
            if record_end > size:
                lost = (f"a truncated {name} record at byte {end}: {record_end - end} bytes declared, "
                        f"{size - end} in the file{in_memory}")
                break
            f.seek(0 if header is None else end)  # the first next() reads the magic too
            try:
                record = next(records_iter)
                if f.tell() != record_end:
                    raise ValueError(f"parsed {f.tell() - end} bytes of {record_end - end}")
                if isinstance(record, Chunk):
                    parsed = breakup_chunk(record, validate_crc=True)  # CRC of the uncompressed records
                elif isinstance(record, Attachment):
                    f.seek(end + RECORD_HEAD_B)
                    body = f.read(length)
                    crc = int.from_bytes(body[-4:], "little")
                    if crc and zlib.crc32(body[:-4]) != crc:
                        raise ValueError(f"attachment CRC {zlib.crc32(body[:-4]):#010x} != recorded {crc:#010x}")
            except (McapError, struct.error, ValueError, zstandard.ZstdError, EOFError, StopIteration) as e:
                lost = f"a corrupt {name} record at byte {end} ({type(e).__name__}: {e}){in_memory}"
                break
            end = record_end
            if isinstance(record, Header):
                header = record
            elif isinstance(record, Chunk):
                kept.extend(parsed)
                chunks += 1
            elif isinstance(record, DataEnd):
                finished, lost = True, "nothing: the data section is complete (DataEnd record found)"
                break
            elif not isinstance(record, MessageIndex):  # indexes are rebuilt by the writer
                kept.append(record)
    if header is None:
        raise RecordingError(f"{path}: nothing to recover: no MCAP header record ({lost})")
    return _Scan(header=header, records=kept, chunks=chunks, bytes_read_b=end, file_size_b=size,
                 finished=finished, lost=lost)


def _drop_cut_frame_block(path: Path, records: list[Any]) -> tuple[list[Any], int]:
    """Drop the last ``/truss/q`` block and its Foxglove frames if some of those frames are missing.

    ``add_truss_frames`` writes one ``/truss/q`` message, then a ``/truss/nodes`` and a
    ``/truss/scene`` message per frame; a chunk may end among them, and
    ``read_recording`` requires one of each per frame.
    """
    topic_of = {r.id: r.topic for r in records if isinstance(r, Channel)}

    def topic(r: Any) -> str | None:
        return topic_of.get(r.channel_id) if isinstance(r, Message) else None

    def counts(recs: list[Any]) -> tuple[int, int, int]:
        try:
            n_q = sum(len(SignalBlockMsg.FromString(r.data).t_s) for r in recs if topic(r) == TOPIC_FRAMES_Q)
        except DecodeError as e:
            raise RecordingError(f"{path}: corrupt {TOPIC_FRAMES_Q} message ({e})") from e
        return (n_q, sum(topic(r) == TOPIC_NODES for r in recs), sum(topic(r) == TOPIC_SCENE for r in recs))

    n_q, n_nodes, n_scene = counts(records)
    if n_q == n_nodes == n_scene:
        return records, 0
    q_at = [i for i, r in enumerate(records) if topic(r) == TOPIC_FRAMES_Q]
    last = q_at[-1] if q_at else -1
    drop = {i for i, r in enumerate(records) if i == last or (i > last and topic(r) in (TOPIC_NODES, TOPIC_SCENE))}
    kept = [r for i, r in enumerate(records) if i not in drop]
    n_q, n_nodes, n_scene = counts(kept)
    if not n_q == n_nodes == n_scene:
        raise RecordingError(f"{path}: {n_nodes} {TOPIC_NODES} and {n_scene} {TOPIC_SCENE} messages for {n_q} "
                             "truss frames, also before the last frame block: not a file McapRecorder wrote")
    return kept, len(drop)


def _recovery_tmp(out: Path) -> Path:
    """Where ``recover_mcap`` writes ``out``: not ``partial_path(out)``, which is usually the source."""
    return out.with_name(out.stem + ".recovered" + PARTIAL_INFIX + out.suffix)


def _check_recovery_target(partial: Path, out: Path) -> None:
    """``out`` must be a new final name; its partial name may exist only as the source itself."""
    if is_partial_path(out):
        raise RecordingError(f"{out}: the recovered file needs a final name, not a {PARTIAL_INFIX}{out.suffix} one")
    if out.exists():
        raise RecordingExistsError(f"{out}: file exists; a recording is never overwritten "
                                   "(choose a new path or delete it)")
    other = partial_path(out)
    if other.exists() and not other.samefile(partial):  # a live recorder may be writing it
        raise partial_exists_error(out, "recording")


def _write_records(source: Path, f: Any, header: Header, records: list[Any],
                   recovery: dict[str, str] | None) -> None:
    """Write ``records`` in order as a finished MCAP file, ids renumbered by the writer."""
    writer = start_writer(f, profile=header.profile, library=header.library, chunk_size_b=DEFAULT_CHUNK_SIZE_B)
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    for r in records:
        if isinstance(r, Schema) and r.id not in schema_ids:
            schema_ids[r.id] = writer.register_schema(name=r.name, encoding=r.encoding, data=r.data)
        elif isinstance(r, Channel) and r.id not in channel_ids:
            if r.schema_id not in schema_ids:
                raise RecordingError(f"{source}: channel {r.topic!r} refers to schema {r.schema_id}, never defined")
            channel_ids[r.id] = writer.register_channel(topic=r.topic, message_encoding=r.message_encoding,
                                                        schema_id=schema_ids[r.schema_id], metadata=r.metadata)
        elif isinstance(r, Message):
            if r.channel_id not in channel_ids:
                raise RecordingError(f"{source}: a message on channel {r.channel_id}, never defined")
            writer.add_message(channel_id=channel_ids[r.channel_id], log_time=r.log_time, data=r.data,
                               publish_time=r.publish_time, sequence=r.sequence)
        elif isinstance(r, Metadata):
            writer.add_metadata(r.name, dict(r.metadata))
        elif isinstance(r, Attachment):
            writer.add_attachment(create_time=r.create_time, log_time=r.log_time, name=r.name,
                                  media_type=r.media_type, data=r.data)
    if recovery is not None:
        writer.add_metadata(RECOVERY_METADATA, recovery)
    writer.finish()
    f.flush()


def recover_mcap(partial: str | Path, out: str | Path) -> RecoveryReport:
    """Write the complete part of a partial recording as a new, finished recording.

    How it works is in the module docstring (recovery): the records of ``partial``
    are read in order up to the first cut or corrupt one; everything before it is
    kept except MessageIndex records (the writer rebuilds all indexes) and a cut
    frame block. ``out`` is written as ``<stem>.recovered.partial.mcap``, read back
    with the checks of ``read_recording``, then renamed to ``out``. ``partial`` is
    never changed or deleted. Recovering a finished file copies it.

    Parameters
    ----------
    partial : the unfinished file, normally ``<stem>.partial.mcap`` left by a killed run.
    out : the recovered recording to create: a final name, never overwritten; usually
        ``final_path(partial)`` (``harness recover run.partial.mcap run.mcap``).

    Returns
    -------
    What was recovered and lost; the same counts are in ``out``'s
    ``RECOVERY_METADATA`` record.

    Raises
    ------
    RecordingExistsError : ``out`` exists, or ``partial_path(out)`` exists and is not
        ``partial`` (a recorder may be writing it).
    RecordingError : ``partial`` is missing, not MCAP, not a moms-harness recording,
        or holds no complete chunk (nothing to recover); or the result does not read
        back (then no ``out`` is left).
    """
    partial, out = Path(partial), Path(out)
    if not partial.is_file():
        raise RecordingError(f"{partial}: no such file")
    _check_recovery_target(partial, out)  # before reading a long file
    scan = _scan_partial(partial)
    records, report = _recoverable(partial, out, scan)
    recovery = {"source": partial.name, "source_size_b": str(report.file_size_b),
                "bytes_read_b": str(report.bytes_read_b), "chunks_recovered": str(report.chunks_recovered),
                "messages_recovered": str(report.messages_recovered), "messages_dropped": str(report.messages_dropped),
                "lost": report.lost}
    if any(isinstance(r, Metadata) and r.name == RECOVERY_METADATA for r in records):
        recovery = None  # a recovered file recovered again keeps its first account
    _check_recovery_target(partial, out)
    _write_recovered(partial, out, scan.header, records, recovery)
    return report


def _recoverable(partial: Path, out: Path, scan: _Scan) -> tuple[list[Any], RecoveryReport]:
    """The records to write (a cut frame block dropped) and the report; ``RecordingError`` if none."""
    records = scan.records
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    has_geometry = any(isinstance(r, Message) and r.channel_id in channels
                       and channels[r.channel_id].topic == TOPIC_GEOMETRY for r in records)
    if not has_geometry and not scan.finished:
        raise RecordingError(f"{partial}: nothing to recover: no complete chunk (the first holds the truss geometry); "
                             f"reading stopped at {scan.lost}")
    fmt = next((r for r in records if isinstance(r, Metadata) and r.name == FORMAT_METADATA), None)
    if fmt is None or fmt.metadata.get("format") != FORMAT_NAME:
        raise RecordingError(f"{partial}: not a moms-harness recording (no {FORMAT_METADATA!r} metadata record "
                             f"before byte {scan.bytes_read_b}; MCAP library {scan.header.library!r})")
    if not has_geometry:
        raise RecordingError(f"{partial}: nothing to recover: no message on {TOPIC_GEOMETRY}")
    records, dropped = _drop_cut_frame_block(partial, records)
    messages = [r for r in records if isinstance(r, Message)]
    topics: dict[str, int] = {}
    for m in messages:
        topics[channels[m.channel_id].topic] = topics.get(channels[m.channel_id].topic, 0) + 1
    report = RecoveryReport(
        source=partial, out=out, file_size_b=scan.file_size_b, bytes_read_b=scan.bytes_read_b,
        chunks_recovered=scan.chunks, messages_recovered=len(messages), topics=topics,
        metadata_recovered=sum(isinstance(r, Metadata) for r in records),
        attachments_recovered=sum(isinstance(r, Attachment) for r in records),
        messages_dropped=dropped, finished=scan.finished, lost=scan.lost)
    return records, report


def _write_recovered(partial: Path, out: Path, header: Header, records: list[Any],
                     recovery: dict[str, str] | None) -> None:
    """Write ``out`` under a temporary name, read it back, then rename it; no ``out`` is left on failure."""
    tmp = _recovery_tmp(out)
    try:
        f = open(tmp, "xb")  # noqa: SIM115 (closed below)
    except FileExistsError:
        raise RecordingExistsError(f"{out}: {tmp.name} exists: another recovery of this path is running or "
                                   "was killed; delete it") from None
    except OSError as e:
        raise RecordingError(f"{out}: cannot create the recovered recording ({e.strerror})") from e
    try:
        _write_records(partial, f, header, records, recovery)
    except BaseException:  # KeyboardInterrupt included: leave no half-written output behind
        f.close()
        tmp.unlink()  # safe: created by the exclusive open above
        raise
    f.close()
    try:
        read_path(tmp)
    except RecordingError as e:
        tmp.unlink()  # safe: created by the exclusive open above
        raise RecordingError(f"{out}: the recovered file does not read back, removed ({e})") from e
    rename_finished(tmp, out)
