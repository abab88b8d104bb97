"""Reading a harness run's MCAP record back: ``read_recording`` -> ``Recording`` (format in ``mcap_schema``).

Every record is read once, in file order, every CRC checked; a partial file (a
``.partial.mcap`` name, or no footer) is refused with one line naming ``harness recover``.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema, Statistics
from mcap.stream_reader import StreamReader
from mcap.well_known import SchemaEncoding

from harness.io.mcap_schema import (
    DEFAULT_TIMELINE, FOOTER_BODY_B, FOOTER_CRC_AND_MAGIC_B, FORMAT_METADATA, FORMAT_NAME, FORMAT_VERSION,
    MCAP_MAGIC, MESSAGES_PREFIX, RECORD_HEAD_B, RESERVED_PREFIX, SCHEMA_GEOMETRY, SCHEMA_POINT_CLOUD,
    SCHEMA_SCENE_UPDATE, SCHEMA_SIGNAL_BLOCK, TOPIC_FRAMES_Q, TOPIC_GEOMETRY, TOPIC_NODES, TOPIC_SCENE,
    RecordingError, SignalBlockMsg, TrussGeometryMsg, geometry_from_message)
from harness.io.partial_files import final_path, is_partial_path
from harness.sim.truss import TrussGeometry


@dataclass(frozen=True, eq=False)
class Signal:
    """One recorded signal topic, all blocks concatenated in time order.

    Attributes
    ----------
    t_s : (n,) sample times, s, strictly increasing.
    values : (n, width) samples, in ``units``.
    names : (width,) column names.
    units : (width,) column units (SI, e.g. ``"m/s"``, ``"N"``).
    timeline : name of the clock ``t_s`` is on (``"sim_time"`` for the closed loop).
    n_blocks : number of messages the signal was written in.
    """

    t_s: np.ndarray
    values: np.ndarray
    names: tuple[str, ...]
    units: tuple[str, ...]
    timeline: str
    n_blocks: int


@dataclass(frozen=True, eq=False)
class TrussFrames:
    """Decimated truss frames: exact nodal displacements at the frame times.

    Attributes
    ----------
    t_s : (n_frames,) frame times, s of simulation time.
    q : (n_frames, n_dof) DOF displacements, m.
    frame_rate_hz : decimation rate the frames were taken at, Hz of simulation time.
    """

    t_s: np.ndarray
    q: np.ndarray
    frame_rate_hz: float


@dataclass(frozen=True, eq=False)
class Recording:
    """Everything read back from one MCAP recording.

    Attributes
    ----------
    path : the file.
    library : MCAP header ``library`` string.
    metadata : metadata records by name (the ``FORMAT_METADATA`` record excluded).
    attachments : attachment bytes by name; attachment_media_types : media type by name.
    geometry : the truss geometry.
    signals : by topic, each with its blocks concatenated.
    frames : decimated truss frames, or ``None`` if none were written.
    message_count : number of MCAP messages in the file.
    messages : by topic under ``MESSAGES_PREFIX``: (schema name, log times (n,) ns, publish times
        (n,) ns, the n serialized messages), in sequence order.
    """

    path: Path
    library: str
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    attachment_media_types: dict[str, str]
    geometry: TrussGeometry
    signals: dict[str, Signal]
    frames: TrussFrames | None
    message_count: int
    messages: dict[str, tuple[str, np.ndarray, np.ndarray, tuple[bytes, ...]]]


# --------------------------------------------------------------------------- reader


def read_recording(path: str | Path) -> Recording:
    """Read a recording written by ``McapRecorder``, validating it completely.

    Every record is read once, in file order, with the chunk CRCs, the
    data-section CRC and the summary CRC checked, and per-channel sequence
    numbers checked for gaps.

    Parameters
    ----------
    path : the ``.mcap`` file.

    Raises
    ------
    RecordingError : the file is missing, is partial (a ``.partial.mcap`` name, or
        no footer: the message names ``harness recover``), is not MCAP, is corrupt
        (CRC mismatch, undecodable record), or was not written by this module.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    if is_partial_path(path):
        raise _partial_error(path, "its name marks a recording that was never closed: its writer was killed "
                                   "or lost power")
    return read_path(path)


def _partial_error(path: Path, reason: str) -> RecordingError:
    suggest = final_path(path) if is_partial_path(path) else path.with_name(path.stem + ".recovered" + path.suffix)
    if suggest.exists():
        suggest = suggest.with_name(suggest.stem + ".recovered" + suggest.suffix)
    return RecordingError(f"{path}: partial recording ({reason}); recover its complete chunks with "
                          f"`harness recover {path} {suggest}`")


def read_path(path: Path) -> Recording:
    """``read_recording`` without the name check (``harness.io.mcap_recovery`` reads back its partial output).

    Parameters
    ----------
    path : the file, under any name.
    """
    try:
        with open(path, "rb") as f:
            return _read(f, path)
    except RecordingError:
        raise
    except (McapError, DecodeError, zstandard.ZstdError, struct.error, EOFError, ValueError, KeyError) as e:
        # mcap raises CRCValidationError (a ValueError), EndOfFile, struct.error on cut records
        raise RecordingError(f"{path}: corrupt or truncated MCAP ({type(e).__name__}: {e})") from e


@dataclass(frozen=True, eq=False)
class _Records:
    """Every record of a finished file, read once in file order, grouped by kind."""

    header: Header
    footer: Footer
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, Attachment]
    messages: dict[int, list[Message]]
    statistics: Statistics | None


def _check_footer(f: Any, path: Path, size: int) -> None:
    """The file ends in a Footer record and the closing magic, else it is partial."""
    tail_b = RECORD_HEAD_B + FOOTER_BODY_B + len(MCAP_MAGIC)
    f.seek(max(0, size - tail_b))
    tail = f.read(tail_b)
    if (size < len(MCAP_MAGIC) + tail_b or tail[-len(MCAP_MAGIC):] != MCAP_MAGIC or tail[0] != Opcode.FOOTER
            or int.from_bytes(tail[1:RECORD_HEAD_B], "little") != FOOTER_BODY_B):
        raise _partial_error(path, "no MCAP footer: its writer never finished, e.g. it was killed, lost power "
                                   "or filled the disk")


def _read_records(f: Any, path: Path) -> _Records:
    """All records, chunk and data-section CRCs checked; metadata of the data section only."""
    header: Header | None = None
    footer: Footer | None = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, Attachment] = {}
    messages: dict[int, list[Message]] = {}
    statistics: Statistics | None = None
    data_end = False
    for record in StreamReader(f, validate_crcs=True).records:
        if isinstance(record, Message):
            messages.setdefault(record.channel_id, []).append(record)
        elif isinstance(record, Header):
            header = record
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata) and not data_end:
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            attachments[record.name] = record
        elif isinstance(record, DataEnd):
            data_end = True
        elif isinstance(record, Statistics):
            statistics = record
        elif isinstance(record, Footer):
            footer = record
    if header is None or footer is None or not data_end:
        raise RecordingError(f"{path}: corrupt MCAP (missing header, data end or footer record)")
    return _Records(header=header, footer=footer, schemas=schemas, channels=channels, metadata=metadata,
                    attachments=attachments, messages=messages, statistics=statistics)


def _check_format(path: Path, recs: _Records) -> dict[str, str]:
    """Pop and check the ``FORMAT_METADATA`` record and the message count; returns the format record."""
    fmt = recs.metadata.pop(FORMAT_METADATA, None)
    if fmt is None or fmt.get("format") != FORMAT_NAME:
        raise RecordingError(f"{path}: not a moms-harness recording (no {FORMAT_METADATA!r} metadata record; "
                             f"MCAP library {recs.header.library!r})")
    if fmt.get("version") != FORMAT_VERSION:
        raise RecordingError(f"{path}: recording format version {fmt.get('version')!r}; "
                             f"this reader reads version {FORMAT_VERSION}")
    n_messages = sum(len(m) for m in recs.messages.values())
    if recs.statistics is not None and recs.statistics.message_count != n_messages:
        raise RecordingError(f"{path}: corrupt MCAP ({n_messages} messages, statistics say "
                             f"{recs.statistics.message_count})")
    return fmt


def _in_sequence(path: Path, channel: Channel, msgs: list[Message]) -> list[Message]:
    """The messages of a channel in sequence order; ``RecordingError`` on a gap."""
    msgs = sorted(msgs, key=lambda m: m.sequence)
    if [m.sequence for m in msgs] != list(range(len(msgs))):
        raise RecordingError(f"{path}: channel {channel.topic!r} has gaps in its message sequence numbers")
    return msgs


def _split_channels(path: Path, recs: _Records) -> tuple[dict[str, tuple[Channel, list[Message]]], dict[str, Any]]:
    """(harness topics -> (channel, messages), ``MESSAGES_PREFIX`` topics -> ``Recording.messages`` entries)."""
    by_topic: dict[str, tuple[Channel, list[Message]]] = {}
    raw: dict[str, tuple[str, np.ndarray, np.ndarray, tuple[bytes, ...]]] = {}
    for cid, channel in recs.channels.items():
        schema = recs.schemas.get(channel.schema_id)
        if channel.topic.startswith(MESSAGES_PREFIX):
            if schema is None or schema.encoding != SchemaEncoding.Protobuf:
                raise RecordingError(f"{path}: channel {channel.topic!r} has no protobuf schema")
            msgs = _in_sequence(path, channel, recs.messages.get(cid, []))
            raw[channel.topic] = (schema.name, np.array([m.log_time for m in msgs], dtype=np.int64),
                                  np.array([m.publish_time for m in msgs], dtype=np.int64),
                                  tuple(m.data for m in msgs))
            continue
        expected = {TOPIC_GEOMETRY: SCHEMA_GEOMETRY, TOPIC_NODES: SCHEMA_POINT_CLOUD,
                    TOPIC_SCENE: SCHEMA_SCENE_UPDATE}.get(channel.topic, SCHEMA_SIGNAL_BLOCK)
        if schema is None or schema.name != expected or schema.encoding != SchemaEncoding.Protobuf:
            raise RecordingError(f"{path}: channel {channel.topic!r} has schema "
                                 f"{schema.name if schema else None!r}, expected protobuf {expected!r}")
        by_topic[channel.topic] = (channel, _in_sequence(path, channel, recs.messages.get(cid, [])))
    return by_topic, raw


def _geometry(path: Path, by_topic: dict[str, tuple[Channel, list[Message]]]) -> TrussGeometry:
    geometry_msgs = by_topic.get(TOPIC_GEOMETRY, (None, []))[1]
    if len(geometry_msgs) != 1:
        raise RecordingError(f"{path}: {len(geometry_msgs)} messages on {TOPIC_GEOMETRY}, expected 1")
    try:
        return geometry_from_message(TrussGeometryMsg.FromString(geometry_msgs[0].data))
    except ValueError as e:
        raise RecordingError(f"{path}: invalid truss geometry ({e})") from e


def _frames(path: Path, by_topic: dict[str, tuple[Channel, list[Message]]], geometry: TrussGeometry,
            fmt: dict[str, str]) -> TrussFrames | None:
    """The ``/truss/q`` frames, checked against the geometry and one Foxglove frame of each kind per frame."""
    frames = None
    q_msgs = by_topic.get(TOPIC_FRAMES_Q, (None, []))[1]
    if q_msgs:
        q = _concat_blocks(path, TOPIC_FRAMES_Q, q_msgs, DEFAULT_TIMELINE)
        if q.names != geometry.dof_names:
            raise RecordingError(f"{path}: {TOPIC_FRAMES_Q} columns do not match the geometry's DOF")
        frames = TrussFrames(t_s=q.t_s, q=q.values, frame_rate_hz=float(fmt["frame_rate_hz"]))
    n_frames = 0 if frames is None else frames.t_s.size
    for topic in (TOPIC_NODES, TOPIC_SCENE):
        n = len(by_topic.get(topic, (None, []))[1])
        if n != n_frames:
            raise RecordingError(f"{path}: {n} messages on {topic} for {n_frames} truss frames")
    return frames


def _read(f: Any, path: Path) -> Recording:
    size = path.stat().st_size
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    _check_footer(f, path, size)
    f.seek(0)
    recs = _read_records(f, path)
    _check_summary_crc(f, path, size, recs.footer)
    fmt = _check_format(path, recs)
    by_topic, raw = _split_channels(path, recs)
    geometry = _geometry(path, by_topic)
    signals = {topic: _concat_blocks(path, topic, msgs, channel.metadata.get("timeline", DEFAULT_TIMELINE))
               for topic, (channel, msgs) in by_topic.items() if not topic.startswith(RESERVED_PREFIX) and msgs}
    return Recording(
        path=path, library=recs.header.library, metadata=recs.metadata,
        attachments={n: a.data for n, a in recs.attachments.items()},
        attachment_media_types={n: a.media_type for n, a in recs.attachments.items()},
        geometry=geometry, signals=signals, frames=_frames(path, by_topic, geometry, fmt),
        message_count=sum(len(m) for m in recs.messages.values()), messages=raw)


def _check_summary_crc(f: Any, path: Path, size: int, footer: Footer) -> None:
    """Footer.summary_crc covers the summary section up to the footer's crc field."""
    if footer.summary_start == 0 or footer.summary_crc == 0:
        return
    f.seek(footer.summary_start)
    crc = zlib.crc32(f.read(size - FOOTER_CRC_AND_MAGIC_B - footer.summary_start))
    if crc != footer.summary_crc:
        raise RecordingError(f"{path}: corrupt MCAP (summary CRC {crc:#010x} != footer's {footer.summary_crc:#010x})")


def _concat_blocks(path: Path, topic: str, msgs: list[Message], timeline: str) -> Signal:
    blocks = [SignalBlockMsg.FromString(m.data) for m in msgs]
    first = blocks[0]
    width = first.width
    names, units = tuple(first.names), tuple(first.units)
    ts, vs = [], []
    for k, b in enumerate(blocks):
        t, v = np.array(b.t_s, dtype=float), np.array(b.values, dtype=float)
        if b.width != width or tuple(b.names) != names or tuple(b.units) != units or v.size != t.size * width:
            raise RecordingError(f"{path}: block {k} of {topic!r} is inconsistent with block 0 "
                                 f"(width {b.width} vs {width}, {v.size} values for {t.size} samples)")
        ts.append(t)
        vs.append(v.reshape(t.size, width))
    t_s = np.concatenate(ts)
    if np.any(np.diff(t_s) <= 0):
        raise RecordingError(f"{path}: {topic!r} sample times are not strictly increasing")
    return Signal(t_s=t_s, values=np.concatenate(vs), names=names, units=units, timeline=timeline,
                  n_blocks=len(blocks))
