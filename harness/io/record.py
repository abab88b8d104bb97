"""MCAP record of a harness run: schemas, channels, metadata, attachments, reading back.

MCAP is the record, Rerun is a view: everything ``harness.io.view`` draws is rebuilt
from what this module writes. Signals are stored in blocks, one protobuf message
per block of samples (``moms_harness.SignalBlock``), because one message per
1 kHz sample would cost as much as the simulation itself. The truss geometry is
one ``moms_harness.TrussGeometry`` message. Decimated truss frames are stored
three ways: exactly, as a ``SignalBlock`` of nodal displacements on
``/truss/q`` (what ``read_recording`` returns), and for other tools (Foxglove,
``rerun file.mcap``) as ``foxglove.PointCloud`` node positions on
``/truss/nodes`` and ``foxglove.SceneUpdate`` bars (LINE_LIST) on
``/truss/scene``, in the world x-z plane (y = 0).

File layout: zstd chunks, chunk CRCs and a data-section CRC, summary with chunk,
message, metadata and attachment indexes. A metadata record named
``FORMAT_METADATA`` marks files written here; ``read_recording`` rejects files
without it. Times: ``log_time`` of a block is its first sample time in ns of
simulation time (not wall time), so a run starts near 0.

Interrupts: ``McapRecorder.__exit__`` finishes the file (summary, indexes,
footer) however the ``with`` block is left, by an exception too
(``KeyboardInterrupt`` and ``harness.cancel.Cancelled`` included). The recorder
installs no signal handlers. Run it inside ``harness.cancel.signals_cancel``:
there the first SIGINT/SIGTERM only sets a flag, so no write is cut in half,
and the loop feeding the recorder stops between blocks (``CancelToken.check``),
leaving a file that holds every block handed over. A ``KeyboardInterrupt``
raised inside a write (a Ctrl-C outside ``signals_cancel``, or a second signal
within it) can leave the last chunk unreadable.

Crash consistency: a file under its final name is always finished. The
recorder writes ``partial_path(path)`` (``run.mcap`` is ``run.partial.mcap``
until closed) and only after the footer is written, flushed and fsync'ed renames
it to ``path`` (``os.replace``, then an fsync of the directory so the rename
survives a power cut). SIGKILL, a power cut or a failing ``finish`` leave only
the ``.partial.mcap``; ``read_recording`` refuses it with one line naming
``harness recover``. A recorder refuses to start while either name exists.

Recovery (``recover_mcap``): an MCAP file is the magic, then records, each
``opcode (1 byte) | length (8 bytes, little endian) | body``. The data section
here is a Header, metadata and attachment records (written at once), and Chunk
records, each followed by its MessageIndex records; summary and Footer come
only from ``finish``. Messages (and the schema and channel records registered
with them) are collected in memory until the chunk holds ``chunk_size_b``
uncompressed bytes, then written as one zstd-compressed Chunk record whose
header carries the CRC32 of the uncompressed records. The recorder writes a
first chunk at once (schemas, the fixed channels, the geometry), so any file
that got past the constructor can be recovered. A killed writer leaves whole
records followed by at most one cut record (usually the Chunk being written, or
its MessageIndex records), and loses the chunk it was still filling in memory
(and what sat in the file object's 8 KiB buffer: the file on disk is always a
byte prefix of what the writer wrote).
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
closed-loop run at ``DEFAULT_CHUNK_SIZE_B``). A frame block (``/truss/q`` and its Foxglove frames) cut at a
chunk end is dropped whole, so the result passes ``read_recording``. The result
is written like a recording (same writer settings, the source's header strings,
its format record, plus a ``RECOVERY_METADATA`` record) to a partial name,
read back completely, and only then renamed to its final name.
"""

from __future__ import annotations

import os
import re
import struct
import sys
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from harness.io.rundir import PARTIAL

#: Value of the ``format`` key of the ``FORMAT_METADATA`` record.
FORMAT_NAME = "moms-harness-mcap"
#: Version of the layout described in the module docstring.
FORMAT_VERSION = "1"
#: Name of the metadata record that marks a file as written by this module.
FORMAT_METADATA = "moms_harness.format"
#: Default MCAP header ``library`` string.
DEFAULT_LIBRARY = "moms-harness/0.1.0"
#: Uncompressed chunk size, bytes: 1 MiB holds ~2 s of a 6-wide 1 kHz signal
#: plus the other channels, and keeps random access cheap.
DEFAULT_CHUNK_SIZE_B = 1 << 20
#: Truss frame rate, Hz of simulation time (a smooth animation, 3 % of 1 kHz).
DEFAULT_FRAME_RATE_HZ = 30.0
#: Timeline (clock) name of closed-loop signals; impulse tests may use another.
DEFAULT_TIMELINE = "sim_time"
#: Infix of the name a file has while it is written (``run.mcap`` is ``run.partial.mcap``,
#: ``view.rrd`` is ``view.partial.rrd``): the run directory's temporary infix, so a
#: manifest never lists an unfinished file.
PARTIAL_INFIX = PARTIAL
#: Name of the metadata record ``recover_mcap`` adds: where the data came from, what was lost.
RECOVERY_METADATA = "moms_harness.recovery"

#: Reserved topics (``/truss/...`` cannot be used by ``add_signal_block``).
TOPIC_GEOMETRY = "/truss/geometry"
TOPIC_FRAMES_Q = "/truss/q"
TOPIC_NODES = "/truss/nodes"
TOPIC_SCENE = "/truss/scene"
RESERVED_PREFIX = "/truss/"
#: Topics of other protobuf messages (``McapRecorder.add_messages``), e.g. ``harness.sil``'s wire
#: messages; ``read_recording`` returns them undecoded in ``Recording.messages``.
MESSAGES_PREFIX = "/messages/"
#: Conventional closed-loop signal topics (the view plots y and u by default).
TOPIC_Y = "/signals/y"
TOPIC_U = "/signals/u"
TOPIC_W = "/signals/w"
TOPIC_V = "/signals/v"
TOPIC_Z = "/signals/z"
TOPIC_XHAT = "/signals/xhat"

#: Foxglove frame id of the truss plane; x along the span, z up, y = 0.
WORLD_FRAME = "world"
#: Foxglove drawing: bar line thickness, m, and colour (RGBA, 0..1).
SCENE_BAR_THICKNESS_M = 0.02
SCENE_BAR_RGBA = (0.2, 0.4, 0.8, 1.0)
SCENE_ENTITY_ID = "truss"

_NS_PER_S = 1_000_000_000
#: Tolerance on ``t * rate`` when deciding the frame tick of a sample, in
#: ticks: keeps a sample at exactly k/rate (up to rounding) on tick k.
_TICK_TOLERANCE = 1e-9
_TOPIC_RE = re.compile(r"^(/[A-Za-z0-9_\-]+)+$")
_MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Footer record tail: summary_crc (4 bytes) then the closing magic.
_FOOTER_CRC_AND_MAGIC_B = 4 + len(_MCAP_MAGIC)
#: Record framing: opcode (1 byte) and body length (8 bytes).
_RECORD_HEAD_B = 1 + 8
#: Footer body: summary_start, summary_offset_start (8 bytes each), summary_crc (4 bytes).
_FOOTER_BODY_B = 8 + 8 + 4
#: Records that may appear in the data section (before DataEnd) of a recording.
_DATA_OPCODES = frozenset({Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
                           Opcode.MESSAGE_INDEX, Opcode.ATTACHMENT, Opcode.METADATA, Opcode.DATA_END})


class RecordingError(ValueError):
    """A recording cannot be written or read: the message names the file and the problem."""


class RecordingExistsError(RecordingError, FileExistsError):
    """The target file exists; ``McapRecorder`` never overwrites a recording."""


# --------------------------------------------------------------------------- schemas


def protobuf_messages(file_name: str, package: str, layouts: Mapping[str, Sequence[tuple[str, int, bool]]]
                      ) -> dict[str, type]:
    """Protobuf message classes built at runtime (no protoc), proto3, fields numbered from 1 in order.

    Parameters
    ----------
    file_name : the .proto file name recorded in the descriptor, e.g. ``"moms_harness/record.proto"``.
    package : e.g. ``"moms_harness"``.
    layouts : per message name its fields (name, ``FieldDescriptorProto.TYPE_*``, repeated).

    Returns
    -------
    dict : message name -> class (``SerializeToString``, ``FromString``; the same definition goes
        into the MCAP schema through ``build_file_descriptor_set``).
    """
    fld = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name=file_name, package=package, syntax="proto3")
    for msg_name, fields in layouts.items():
        msg = fdp.message_type.add(name=msg_name)
        for number, (name, ftype, repeated) in enumerate(fields, start=1):
            msg.field.add(name=name, number=number, type=ftype,
                          label=fld.LABEL_REPEATED if repeated else fld.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.{n}")) for n in layouts}


def _message_classes() -> dict[str, type]:
    """The ``moms_harness`` record messages."""
    fld = descriptor_pb2.FieldDescriptorProto
    layouts = {
        "SignalBlock": [  # (n,) times; (n, width) values, row-major
            ("t_s", fld.TYPE_DOUBLE), ("width", fld.TYPE_UINT32), ("values", fld.TYPE_DOUBLE),
            ("names", fld.TYPE_STRING), ("units", fld.TYPE_STRING)],
        "TrussGeometry": [
            ("node_names", fld.TYPE_STRING), ("node_x_m", fld.TYPE_DOUBLE),
            ("node_z_m", fld.TYPE_DOUBLE), ("bar_node_i", fld.TYPE_UINT32),
            ("bar_node_j", fld.TYPE_UINT32), ("dof_names", fld.TYPE_STRING),
            ("dof_node", fld.TYPE_UINT32), ("dof_dir", fld.TYPE_UINT32),
            ("actuator_names", fld.TYPE_STRING), ("actuator_dof", fld.TYPE_UINT32),
            ("sensor_names", fld.TYPE_STRING), ("sensor_dof", fld.TYPE_UINT32),
            ("bay_length_m", fld.TYPE_DOUBLE)],
    }
    scalar = {"width", "bay_length_m"}
    return protobuf_messages("moms_harness/record.proto", "moms_harness",
                             {m: [(n, t, n not in scalar) for n, t in f] for m, f in layouts.items()})


_CLASSES = _message_classes()
SignalBlockMsg = _CLASSES["SignalBlock"]
TrussGeometryMsg = _CLASSES["TrussGeometry"]
SCHEMA_SIGNAL_BLOCK = SignalBlockMsg.DESCRIPTOR.full_name
SCHEMA_GEOMETRY = TrussGeometryMsg.DESCRIPTOR.full_name
SCHEMA_POINT_CLOUD = PointCloud.DESCRIPTOR.full_name
SCHEMA_SCENE_UPDATE = SceneUpdate.DESCRIPTOR.full_name


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class TrussGeometry:
    """What a view needs to draw the truss: nodes, bars, DOF, actuator and sensor DOF.

    Attributes
    ----------
    node_names : (n_nodes,) names.
    node_xy : (n_nodes, 2) float array, m; columns are world x and z.
    bars : (n_bars, 2) int array of node indices.
    dof_names : (n_dof,) names ``<node>_<x|z>``; the columns of q.
    dof_node : (n_dof,) int array, node index of each DOF.
    dof_dir : (n_dof,) int array, 0 for x, 1 for z.
    actuator_names : (n_u,) names; actuator_dof : (n_u,) int array, DOF of each force.
    sensor_names : (n_y,) names; sensor_dof : (n_y,) int array, DOF of each velocity sensor.
    bay_length_m : bay length, m (the length scale of the drawing).
    """

    node_names: tuple[str, ...]
    node_xy: np.ndarray
    bars: np.ndarray
    dof_names: tuple[str, ...]
    dof_node: np.ndarray
    dof_dir: np.ndarray
    actuator_names: tuple[str, ...]
    actuator_dof: np.ndarray
    sensor_names: tuple[str, ...]
    sensor_dof: np.ndarray
    bay_length_m: float

    @classmethod
    def from_truss(cls, truss: Any) -> TrussGeometry:
        """Geometry of a ``harness.sim.truss.Truss`` (DOF of inputs and sensors from its B and C)."""
        dof_names = tuple(truss.dof_names)
        geometry = cls(
            node_names=tuple(truss.node_names), node_xy=np.array(truss.node_xy, dtype=float),
            bars=np.array(truss.bars, dtype=np.int64), dof_names=dof_names,
            dof_node=np.array(truss.dof_node, dtype=np.int64), dof_dir=np.array(truss.dof_dir, dtype=np.int64),
            actuator_names=tuple(truss.actuator_names), actuator_dof=np.asarray(truss.actuator_dof, dtype=np.int64),
            sensor_names=tuple(truss.sensor_names), sensor_dof=np.asarray(truss.sensor_dof, dtype=np.int64),
            bay_length_m=float(truss.spec.bay_length_m))
        geometry.validate()
        return geometry

    @property
    def n_nodes(self) -> int:
        return len(self.node_names)

    @property
    def n_bars(self) -> int:
        return self.bars.shape[0]

    @property
    def n_dof(self) -> int:
        return len(self.dof_names)

    @property
    def bar_length_m(self) -> np.ndarray:
        """(n_bars,) undeformed bar lengths, m."""
        d = self.node_xy[self.bars[:, 1]] - self.node_xy[self.bars[:, 0]]
        return np.hypot(d[:, 0], d[:, 1])

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistent field."""
        n_nodes, n_dof = self.n_nodes, self.n_dof
        if self.node_xy.shape != (n_nodes, 2) or not np.all(np.isfinite(self.node_xy)):
            raise ValueError(f"geometry.node_xy has shape {self.node_xy.shape}: must be finite ({n_nodes}, 2)")
        if self.bars.ndim != 2 or self.bars.shape[1] != 2 or self.bars.size == 0:
            raise ValueError(f"geometry.bars has shape {self.bars.shape}: must be (n_bars >= 1, 2)")
        for key, arr, upper in (("bars", self.bars, n_nodes), ("dof_node", self.dof_node, n_nodes),
                                ("dof_dir", self.dof_dir, 2), ("actuator_dof", self.actuator_dof, n_dof),
                                ("sensor_dof", self.sensor_dof, n_dof)):
            if arr.size and (arr.min() < 0 or arr.max() >= upper):
                raise ValueError(f"geometry.{key} has values in [{arr.min()}, {arr.max()}]: must be in [0, {upper})")
        for key, arr, names in (("dof_node", self.dof_node, self.dof_names),
                                ("dof_dir", self.dof_dir, self.dof_names),
                                ("actuator_dof", self.actuator_dof, self.actuator_names),
                                ("sensor_dof", self.sensor_dof, self.sensor_names)):
            if arr.shape != (len(names),):
                raise ValueError(f"geometry.{key} has shape {arr.shape}: must be ({len(names)},), one per name")
        if len(set(zip(self.dof_node.tolist(), self.dof_dir.tolist()))) != n_dof:
            raise ValueError("geometry.dof_node/dof_dir: two DOF are the same node and direction")
        if np.any(self.bar_length_m <= 0):
            raise ValueError("geometry.bars: a bar has zero length")
        if not np.isfinite(self.bay_length_m) or self.bay_length_m <= 0:
            raise ValueError(f"geometry.bay_length_m = {self.bay_length_m!r}: must be a finite number > 0")

    def nodal_displacement(self, q: np.ndarray) -> np.ndarray:
        """Displacement of every node (zero at fixed nodes).

        Parameters
        ----------
        q : (n, n_dof) array of DOF displacements, m.

        Returns
        -------
        (n, n_nodes, 2) array, m; last axis is world x, z.
        """
        d = np.zeros((q.shape[0], self.n_nodes, 2))
        d[:, self.dof_node, self.dof_dir] = q
        return d

    def node_positions(self, q: np.ndarray, *, magnification: float = 1.0) -> np.ndarray:
        """Node positions x0 + magnification * d, (n, n_nodes, 2) array, m (world x, z)."""
        return self.node_xy[None, :, :] + magnification * self.nodal_displacement(q)

    def bar_strain(self, q: np.ndarray) -> np.ndarray:
        """Axial bar strain (elongation / length), linearized in q.

        eps_b = e_b . (d_j - d_i) / L_b with e_b the unit vector from node i to j, the
        same small-displacement kinematics as the stiffness matrix K.

        Parameters
        ----------
        q : (n, n_dof) array of DOF displacements, m.

        Returns
        -------
        (n, n_bars) array, dimensionless; positive is tension.
        """
        d = self.nodal_displacement(q)
        length = self.bar_length_m
        e = (self.node_xy[self.bars[:, 1]] - self.node_xy[self.bars[:, 0]]) / length[:, None]
        rel = d[:, self.bars[:, 1], :] - d[:, self.bars[:, 0], :]
        return np.einsum("nbk,bk->nb", rel, e) / length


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


class FrameDecimator:
    """Picks samples at a fixed rate of simulation time, the same way whatever the blocking.

    Sample i is a frame when its tick ``floor(t_i * rate_hz)`` is above the tick of
    every earlier sample: the first sample at or after each time k / rate_hz. The
    choice depends only on the sample times, not on how they are split into
    blocks, so the recorder and the view (live or replayed) pick the same frames.
    This object is stateful (the last tick seen); use one per stream of samples.

    Parameters
    ----------
    rate_hz : frame rate, Hz of simulation time, > 0.
    """

    def __init__(self, rate_hz: float):
        if not np.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"frame rate_hz = {rate_hz!r}: must be a finite number > 0")
        self.rate_hz = float(rate_hz)
        self._last_tick = -np.inf

    def select(self, t_s: np.ndarray) -> np.ndarray:
        """Indices into ``t_s`` (non-decreasing, s) of the frame samples, in order."""
        tick = np.floor(np.asarray(t_s, dtype=float) * self.rate_hz + _TICK_TOLERANCE)
        if tick.size == 0:
            return np.zeros(0, dtype=np.int64)
        prev = np.concatenate([[self._last_tick], tick[:-1]])
        self._last_tick = max(self._last_tick, float(tick[-1]))
        return np.flatnonzero(tick > prev)


# --------------------------------------------------------------------------- writer


def partial_path(path: str | Path) -> Path:
    """The name a file has while it is written: ``<stem>.partial<suffix>`` beside ``path``.

    Parameters
    ----------
    path : the final name, e.g. ``run.mcap`` (whose partial name is ``run.partial.mcap``).
    """
    path = Path(path)
    return path.with_name(path.stem + PARTIAL_INFIX + path.suffix)


def is_partial_path(path: str | Path) -> bool:
    """Whether ``path`` is named like an unfinished file (``<stem>.partial<suffix>``).

    Parameters
    ----------
    path : any file name.
    """
    return Path(path).stem.endswith(PARTIAL_INFIX)


def final_path(partial: str | Path) -> Path:
    """The final name of a partial file: ``run.partial.mcap`` -> ``run.mcap``.

    Parameters
    ----------
    partial : a name for which ``is_partial_path`` holds.

    Raises
    ------
    ValueError : ``partial`` is not a partial name.
    """
    partial = Path(partial)
    if not is_partial_path(partial):
        raise ValueError(f"{partial}: not a partial name (<stem>{PARTIAL_INFIX}<suffix>)")
    return partial.with_name(partial.stem[: -len(PARTIAL_INFIX)] + partial.suffix)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (POSIX; Windows has no directory fsync)."""
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def rename_finished(partial: str | Path, final: str | Path) -> None:
    """Publish a finished file: fsync it, rename it to its final name, fsync the directory.

    The data reach the disk before the rename does, so after a power cut the final
    name holds either nothing or the whole file.

    Parameters
    ----------
    partial : the finished file (closed by its writer).
    final : its final name, in the same directory; must not exist.

    Raises
    ------
    RecordingExistsError : ``final`` appeared while the file was written (it is not
        overwritten; the finished file stays at ``partial``).
    """
    partial, final = Path(partial), Path(final)
    with open(partial, "rb") as f:
        os.fsync(f.fileno())
    if final.exists():
        raise RecordingExistsError(f"{final}: file appeared while it was written; it is not overwritten "
                                   f"(the finished file is {partial})")
    os.replace(partial, final)
    _fsync_dir(final.parent)


def _check_new(path: Path, what: str) -> None:
    """Refuse a final name that is a partial name, exists, or whose partial file exists."""
    if is_partial_path(path):
        raise RecordingError(f"{path}: a {what}'s name must not end in {PARTIAL_INFIX}{path.suffix} "
                             "(reserved for unfinished files)")
    if path.exists():
        raise RecordingExistsError(f"{path}: file exists; a {what} is never overwritten "
                                   "(choose a new path or delete it)")
    if partial_path(path).exists():
        raise _partial_exists(path, what)


def _partial_exists(path: Path, what: str) -> RecordingExistsError:
    tmp = partial_path(path)
    return RecordingExistsError(f"{path}: {tmp.name} exists, an unfinished {what} of this path (was a run "
                                f"killed?); recover it with `harness recover {tmp} {path}` or delete it")


def _create_partial(path: Path, what: str) -> Any:
    """Open ``partial_path(path)`` for writing, refusing as ``_check_new`` does."""
    _check_new(path, what)
    try:
        return open(partial_path(path), "xb")  # noqa: SIM115 (closed by the caller)
    except FileExistsError:  # created since the check
        raise _partial_exists(path, what) from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot create the {what} ({e.strerror})") from e


def _start_writer(f: Any, *, profile: str, library: str, chunk_size_b: int) -> Writer:
    """The MCAP writer of every file this module writes: zstd chunks, chunk and data-section CRCs."""
    writer = Writer(f, chunk_size=chunk_size_b, compression=CompressionType.ZSTD,
                    enable_crcs=True, enable_data_crcs=True)
    writer.start(profile=profile, library=library)
    return writer


def _check_topic(topic: str) -> None:
    if not isinstance(topic, str) or not _TOPIC_RE.match(topic):
        raise ValueError(f"topic {topic!r}: must look like '/a/b' (letters, digits, '_', '-')")


def _check_str_dict(what: str, data: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(data, Mapping):
        raise ValueError(f"{what}: must be a dict of str to str, got {type(data).__name__}")
    for k, v in data.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise ValueError(f"{what}[{k!r}] = {v!r}: keys and values must be str")
    return dict(data)


def _check_times(what: str, t_s: np.ndarray, after_s: float | None) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{what}: t_s has shape {t.shape}: must be (n,)")
    if t.size == 0:
        return t
    if not np.all(np.isfinite(t)) or t[0] < 0:
        raise ValueError(f"{what}: t_s must be finite and >= 0 (got first {t[0]!r})")
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ValueError(f"{what}: t_s must be strictly increasing; t_s[{k}] = {t[k]!r} >= t_s[{k + 1}] = {t[k + 1]!r}")
    if after_s is not None and t[0] <= after_s:
        raise ValueError(f"{what}: block starts at t = {t[0]!r} s, "
                         f"not after the previous block's last t = {after_s!r} s")
    return t


def _ns(t_s: float) -> int:
    return int(round(t_s * _NS_PER_S))


@dataclass(frozen=True, eq=False)
class _SignalChannel:
    channel_id: int
    names: tuple[str, ...]
    units: tuple[str, ...]
    timeline: str


class McapRecorder:
    """Writes one run to a new MCAP file; use as a context manager.

    The file is written as ``partial_path(path)`` and renamed to ``path`` by
    ``close`` once finished (see the module docstring, crash consistency).

    Parameters
    ----------
    path : file to create; an existing file is never overwritten.
    geometry : the truss (written once, as ``/truss/geometry``).
    metadata : metadata records to write at once, ``{name: {key: value}}`` (all str).
    library : MCAP header ``library`` string.
    frame_rate_hz : decimation rate of ``add_truss_frames``, Hz of simulation time.
    foxglove_magnification : displacement magnification of the Foxglove channels
        (``/truss/nodes``, ``/truss/scene``) only; 1 draws true positions. The exact
        q on ``/truss/q`` is never scaled.
    chunk_size_b : uncompressed chunk size, bytes.

    Raises
    ------
    RecordingExistsError : ``path`` or ``partial_path(path)`` exists.
    RecordingError : ``path``'s directory does not exist or cannot be written, or
        ``path`` itself is a partial name.
    """

    def __init__(self, path: str | Path, *, geometry: TrussGeometry,
                 metadata: Mapping[str, Mapping[str, str]] | None = None,
                 library: str = DEFAULT_LIBRARY, frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ,
                 foxglove_magnification: float = 1.0, chunk_size_b: int = DEFAULT_CHUNK_SIZE_B):
        geometry.validate()
        if not np.isfinite(foxglove_magnification) or foxglove_magnification <= 0:
            raise ValueError(f"foxglove_magnification = {foxglove_magnification!r}: must be a finite number > 0")
        if not isinstance(chunk_size_b, int) or chunk_size_b < 1024:
            raise ValueError(f"chunk_size_b = {chunk_size_b!r}: must be an integer >= 1024")
        initial = {}
        for name, data in (metadata or {}).items():
            if not isinstance(name, str) or not name or name == FORMAT_METADATA:
                raise ValueError(f"metadata name {name!r}: must be a non-empty str other than {FORMAT_METADATA!r}")
            initial[name] = _check_str_dict(f"metadata {name!r}", data)
        self.path = Path(path)
        #: Where the file is until ``close`` renames it to ``path``.
        self.partial_path = partial_path(self.path)
        self.geometry = geometry
        self._decimator = FrameDecimator(frame_rate_hz)
        self._magnification = float(foxglove_magnification)
        self._scene_template = self._make_scene_template()
        self._file = _create_partial(self.path, "recording")
        self._closed = False
        self._sequence: dict[int, int] = {}
        self._channels: dict[str, _SignalChannel] = {}
        self._message_channels: dict[str, tuple[int, str]] = {}
        self._last_t: dict[str, float] = {}
        self._metadata_names: set[str] = set()
        self._attachment_names: set[str] = set()
        self._last_log_time_ns = 0
        self._message_count = 0
        try:
            self._writer = _start_writer(self._file, profile="", library=library, chunk_size_b=chunk_size_b)
            self._schema_ids = {
                cls.DESCRIPTOR.full_name: self._writer.register_schema(
                    name=cls.DESCRIPTOR.full_name, encoding=SchemaEncoding.Protobuf,
                    data=build_file_descriptor_set(cls).SerializeToString())
                for cls in (SignalBlockMsg, TrussGeometryMsg, PointCloud, SceneUpdate)}
            self._writer.add_metadata(FORMAT_METADATA, {
                "format": FORMAT_NAME, "version": FORMAT_VERSION,
                "frame_rate_hz": repr(self._decimator.rate_hz),
                "foxglove_magnification": repr(self._magnification)})
            self._fixed_channels = {
                topic: self._register(topic, schema, {})
                for topic, schema in ((TOPIC_GEOMETRY, SCHEMA_GEOMETRY), (TOPIC_FRAMES_Q, SCHEMA_SIGNAL_BLOCK),
                                      (TOPIC_NODES, SCHEMA_POINT_CLOUD), (TOPIC_SCENE, SCHEMA_SCENE_UPDATE))}
            self._write(self._fixed_channels[TOPIC_GEOMETRY], 0, _geometry_message(geometry).SerializeToString())
            for name, data in initial.items():
                self._writer.add_metadata(name, data)
                self._metadata_names.add(name)
            # a first chunk now (schemas, fixed channels, geometry): any partial file is recoverable
            self._writer.flush()
        except BaseException:  # nothing useful was written: leave no file behind
            self._file.close()
            self.partial_path.unlink()  # safe: this recorder created it (opened exclusively above)
            raise

    # -- context manager

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        """Finish the file however the ``with`` block is left (``Cancelled``, any exception)."""
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        """Number of messages written so far."""
        return self._message_count

    def close(self) -> None:
        """Finish the file (summary, indexes, footer), close it and rename it to ``path``; idempotent.

        If finishing fails (disk full, an interrupt inside ``finish``), the file is
        closed and stays at ``partial_path``, and the error propagates.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()
        rename_finished(self.partial_path, self.path)  # fsync, rename, fsync of the directory

    # -- low level

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: the recorder is closed")

    def _register(self, topic: str, schema: str, metadata: dict[str, str]) -> int:
        cid = self._writer.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf,
                                            schema_id=self._schema_ids[schema], metadata=metadata)
        self._sequence[cid] = 0
        return cid

    def _write(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        seq = self._sequence[channel_id]
        self._writer.add_message(channel_id=channel_id, log_time=log_time_ns, publish_time=log_time_ns,
                                 sequence=seq, data=data)
        self._sequence[channel_id] = seq + 1
        self._last_log_time_ns = max(self._last_log_time_ns, log_time_ns)
        self._message_count += 1

    # -- public writes

    def add_signal_block(self, topic: str, t_s: np.ndarray, values: np.ndarray, *, names: Sequence[str],
                         units: str | Sequence[str], timeline: str = DEFAULT_TIMELINE) -> None:
        """Write one block of samples of a signal as one ``SignalBlock`` message.

        Parameters
        ----------
        topic : e.g. ``TOPIC_Y``; not under ``/truss/``.
        t_s : (n,) sample times, s, strictly increasing, >= 0, after the previous
            block of this topic. ``log_time`` of the message is ``t_s[0]`` in ns.
        values : (n, width) samples.
        names : (width,) column names; must be the same in every block of a topic.
        units : unit of every column (one str) or (width,) units, SI.
        timeline : clock of ``t_s``; same in every block of a topic.

        An empty block (n = 0) is checked and then not written.
        """
        self._check_open()
        _check_topic(topic)
        if topic.startswith(RESERVED_PREFIX):
            raise ValueError(f"topic {topic!r}: topics under {RESERVED_PREFIX} are reserved for the truss")
        v = np.asarray(values, dtype=float)
        t = _check_times(topic, t_s, self._last_t.get(topic))
        if v.ndim != 2 or v.shape[0] != t.shape[0] or v.shape[1] == 0:
            raise ValueError(f"{topic}: values has shape {v.shape}: must be ({t.shape[0]}, width >= 1)")
        names = tuple(names)
        units = (units,) * v.shape[1] if isinstance(units, str) else tuple(units)
        if len(names) != v.shape[1] or len(units) != v.shape[1]:
            raise ValueError(f"{topic}: {len(names)} names and {len(units)} units for width {v.shape[1]}")
        if not all(isinstance(s, str) for s in names + units) or not isinstance(timeline, str) or not timeline:
            raise ValueError(f"{topic}: names, units and timeline must be str")
        channel = self._channels.get(topic)
        if channel is not None and (channel.names, channel.units, channel.timeline) != (names, units, timeline):
            raise ValueError(f"{topic}: names/units/timeline {names}/{units}/{timeline!r} differ from the first "
                             f"block's {channel.names}/{channel.units}/{channel.timeline!r}")
        if t.size == 0:
            return
        msg = SignalBlockMsg(t_s=t.tolist(), width=v.shape[1], values=v.ravel().tolist(), names=names, units=units)
        data = msg.SerializeToString()
        if channel is None:
            cid = self._register(topic, SCHEMA_SIGNAL_BLOCK, {"timeline": timeline})
            channel = self._channels[topic] = _SignalChannel(cid, names, units, timeline)
        self._write(channel.channel_id, _ns(t[0]), data)
        self._last_t[topic] = float(t[-1])

    def add_truss_frames(self, t_s: np.ndarray, q: np.ndarray) -> int:
        """Decimate a block of truss states to frames and write them.

        Writes one ``SignalBlock`` with the frames' exact q on ``/truss/q`` and, per
        frame, a ``foxglove.PointCloud`` of node positions (``/truss/nodes``) and a
        ``foxglove.SceneUpdate`` with the bars as a LINE_LIST (``/truss/scene``).

        Parameters
        ----------
        t_s : (n,) sample times, s of simulation time, strictly increasing, after
            the previous call's.
        q : (n, n_dof) DOF displacements, m, columns ``geometry.dof_names``.

        Returns
        -------
        Number of frames written (samples chosen by ``FrameDecimator``).
        """
        self._check_open()
        t = _check_times(TOPIC_FRAMES_Q, t_s, self._last_t.get(TOPIC_FRAMES_Q))
        q = np.asarray(q, dtype=float)
        if q.shape != (t.shape[0], self.geometry.n_dof) or not np.all(np.isfinite(q)):
            raise ValueError(f"q has shape {q.shape}: must be finite ({t.shape[0]}, {self.geometry.n_dof})")
        if t.size == 0:
            return 0
        self._last_t[TOPIC_FRAMES_Q] = float(t[-1])
        idx = self._decimator.select(t)
        if idx.size == 0:
            return 0
        tf, qf = t[idx], q[idx]
        block = SignalBlockMsg(t_s=tf.tolist(), width=qf.shape[1], values=qf.ravel().tolist(),
                               names=self.geometry.dof_names, units=("m",) * qf.shape[1]).SerializeToString()
        pos = self.geometry.node_positions(qf, magnification=self._magnification)
        xyz = np.zeros((len(idx), self.geometry.n_nodes, 3), dtype="<f8")
        xyz[:, :, 0], xyz[:, :, 2] = pos[:, :, 0], pos[:, :, 1]
        clouds, scenes = [], []
        for k in range(len(idx)):
            t_ns = _ns(tf[k])
            sec, nsec = divmod(t_ns, _NS_PER_S)
            cloud = PointCloud(frame_id=WORLD_FRAME, point_stride=24, data=xyz[k].tobytes(), fields=[
                PackedElementField(name=c, offset=8 * i, type=PackedElementField.FLOAT64)
                for i, c in enumerate("xyz")])
            cloud.timestamp.seconds, cloud.timestamp.nanos = sec, nsec
            cloud.pose.orientation.w = 1.0
            scene = SceneUpdate()
            scene.CopyFrom(self._scene_template)
            entity = scene.entities[0]
            entity.timestamp.seconds, entity.timestamp.nanos = sec, nsec
            entity.lines[0].points.extend([Point3(x=x, y=0.0, z=z) for x, z in pos[k].tolist()])
            clouds.append((t_ns, cloud.SerializeToString()))
            scenes.append((t_ns, scene.SerializeToString()))
        self._write(self._fixed_channels[TOPIC_FRAMES_Q], _ns(tf[0]), block)
        for (t_ns, cloud), (_, scene) in zip(clouds, scenes):
            self._write(self._fixed_channels[TOPIC_NODES], t_ns, cloud)
            self._write(self._fixed_channels[TOPIC_SCENE], t_ns, scene)
        return len(idx)

    def _make_scene_template(self) -> SceneUpdate:
        scene = SceneUpdate()
        entity = scene.entities.add(id=SCENE_ENTITY_ID, frame_id=WORLD_FRAME)
        line = entity.lines.add(type=LinePrimitive.LINE_LIST, thickness=SCENE_BAR_THICKNESS_M,
                                color=Color(r=SCENE_BAR_RGBA[0], g=SCENE_BAR_RGBA[1],
                                            b=SCENE_BAR_RGBA[2], a=SCENE_BAR_RGBA[3]))
        line.pose.orientation.w = 1.0
        line.indices.extend(self.geometry.bars.ravel().tolist())
        return scene

    def add_messages(self, topic: str, message_class: type, log_times_ns: Sequence[int],
                     publish_times_ns: Sequence[int], data: Sequence[bytes]) -> None:
        """Write serialized protobuf messages of one class on a topic under ``MESSAGES_PREFIX``.

        The class's schema is registered on first use (as every schema here: its file descriptor
        set), so a reader decodes them with the same definition that encoded them.

        Parameters
        ----------
        topic : under ``MESSAGES_PREFIX``, e.g. ``"/messages/sil/sensor"``.
        message_class : the protobuf message class (one per topic).
        log_times_ns : (n,) simulation times of the messages, ns (non-decreasing per topic).
        publish_times_ns : (n,) e.g. the monotonic wall times they were sent or received, ns.
        data : (n,) the serialized messages.
        """
        self._check_open()
        _check_topic(topic)
        if not topic.startswith(MESSAGES_PREFIX):
            raise ValueError(f"topic {topic!r}: message topics must be under {MESSAGES_PREFIX}")
        name = message_class.DESCRIPTOR.full_name
        if name not in self._schema_ids:
            self._schema_ids[name] = self._writer.register_schema(
                name=name, encoding=SchemaEncoding.Protobuf,
                data=build_file_descriptor_set(message_class).SerializeToString())
        channel = self._message_channels.get(topic)
        if channel is None:
            channel = self._message_channels[topic] = (self._register(topic, name, {}), name)
        elif channel[1] != name:
            raise ValueError(f"{topic}: messages of {name}, but the topic carries {channel[1]}")
        if not len(log_times_ns) == len(publish_times_ns) == len(data):
            raise ValueError(f"{topic}: {len(log_times_ns)} log times, {len(publish_times_ns)} publish times and "
                             f"{len(data)} messages: must be equal")
        cid = channel[0]
        seq = self._sequence[cid]
        for lt, pt, d in zip(log_times_ns, publish_times_ns, data):
            self._writer.add_message(channel_id=cid, log_time=int(lt), publish_time=int(pt), sequence=seq, data=d)
            seq += 1
        self._message_count += seq - self._sequence[cid]
        self._sequence[cid] = seq
        if len(data):
            self._last_log_time_ns = max(self._last_log_time_ns, int(log_times_ns[-1]))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record ``name`` (unique) with str keys and values."""
        self._check_open()
        if not isinstance(name, str) or not name or name == FORMAT_METADATA or name in self._metadata_names:
            raise ValueError(f"metadata name {name!r}: must be a new non-empty str other than {FORMAT_METADATA!r}")
        data = _check_str_dict(f"metadata {name!r}", data)
        self._writer.add_metadata(name, data)
        self._metadata_names.add(name)

    def add_attachment(self, name: str, data: bytes, media_type: str) -> None:
        """Attach a file (e.g. controller matrices as .npz, the config as TOML).

        Parameters
        ----------
        name : unique file name, e.g. ``"controller.npz"``.
        data : the bytes.
        media_type : e.g. ``"application/x-npz"``, ``"application/toml"``.
        """
        self._check_open()
        if not isinstance(name, str) or not name or name in self._attachment_names:
            raise ValueError(f"attachment name {name!r}: must be a new non-empty str")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError(f"attachment {name!r}: data must be bytes, got {type(data).__name__}")
        if not isinstance(media_type, str) or not media_type:
            raise ValueError(f"attachment {name!r}: media_type {media_type!r} must be a non-empty str")
        self._writer.add_attachment(create_time=time.time_ns(), log_time=self._last_log_time_ns,
                                    name=name, media_type=media_type, data=bytes(data))
        self._attachment_names.add(name)


def _geometry_message(g: TrussGeometry) -> Any:
    return TrussGeometryMsg(
        node_names=g.node_names, node_x_m=g.node_xy[:, 0].tolist(), node_z_m=g.node_xy[:, 1].tolist(),
        bar_node_i=g.bars[:, 0].tolist(), bar_node_j=g.bars[:, 1].tolist(), dof_names=g.dof_names,
        dof_node=g.dof_node.tolist(), dof_dir=g.dof_dir.tolist(), actuator_names=g.actuator_names,
        actuator_dof=g.actuator_dof.tolist(), sensor_names=g.sensor_names, sensor_dof=g.sensor_dof.tolist(),
        bay_length_m=g.bay_length_m)


def _geometry_from_message(m: Any) -> TrussGeometry:
    def ints(field: Any) -> np.ndarray:
        return np.array(field, dtype=np.int64)

    g = TrussGeometry(
        node_names=tuple(m.node_names), node_xy=np.column_stack([np.array(m.node_x_m), np.array(m.node_z_m)]),
        bars=np.column_stack([ints(m.bar_node_i), ints(m.bar_node_j)]), dof_names=tuple(m.dof_names),
        dof_node=ints(m.dof_node), dof_dir=ints(m.dof_dir), actuator_names=tuple(m.actuator_names),
        actuator_dof=ints(m.actuator_dof), sensor_names=tuple(m.sensor_names), sensor_dof=ints(m.sensor_dof),
        bay_length_m=float(m.bay_length_m))
    g.validate()
    return g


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
    return _read_path(path)


def _partial_error(path: Path, reason: str) -> RecordingError:
    suggest = final_path(path) if is_partial_path(path) else path.with_name(path.stem + ".recovered" + path.suffix)
    if suggest.exists():
        suggest = suggest.with_name(suggest.stem + ".recovered" + suggest.suffix)
    return RecordingError(f"{path}: partial recording ({reason}); recover its complete chunks with "
                          f"`harness recover {path} {suggest}`")


def _read_path(path: Path) -> Recording:
    """``read_recording`` without the name check (``recover_mcap`` reads back its partial output)."""
    try:
        with open(path, "rb") as f:
            return _read(f, path)
    except RecordingError:
        raise
    except (McapError, DecodeError, zstandard.ZstdError, struct.error, EOFError, ValueError, KeyError) as e:
        # mcap raises CRCValidationError (a ValueError), EndOfFile, struct.error on cut records
        raise RecordingError(f"{path}: corrupt or truncated MCAP ({type(e).__name__}: {e})") from e


def _read(f: Any, path: Path) -> Recording:
    size = path.stat().st_size
    if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    tail_b = _RECORD_HEAD_B + _FOOTER_BODY_B + len(_MCAP_MAGIC)
    f.seek(max(0, size - tail_b))
    tail = f.read(tail_b)
    if (size < len(_MCAP_MAGIC) + tail_b or tail[-len(_MCAP_MAGIC):] != _MCAP_MAGIC or tail[0] != Opcode.FOOTER
            or int.from_bytes(tail[1:_RECORD_HEAD_B], "little") != _FOOTER_BODY_B):
        raise _partial_error(path, "no MCAP footer: its writer never finished, e.g. it was killed, lost power "
                                   "or filled the disk")
    f.seek(0)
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
    _check_summary_crc(f, path, size, footer)
    fmt = metadata.pop(FORMAT_METADATA, None)
    if fmt is None or fmt.get("format") != FORMAT_NAME:
        raise RecordingError(f"{path}: not a moms-harness recording (no {FORMAT_METADATA!r} metadata record; "
                             f"MCAP library {header.library!r})")
    if fmt.get("version") != FORMAT_VERSION:
        raise RecordingError(f"{path}: recording format version {fmt.get('version')!r}; "
                             f"this reader reads version {FORMAT_VERSION}")
    n_messages = sum(len(m) for m in messages.values())
    if statistics is not None and statistics.message_count != n_messages:
        raise RecordingError(f"{path}: corrupt MCAP ({n_messages} messages, statistics say {statistics.message_count})")

    by_topic: dict[str, tuple[Channel, list[Message]]] = {}
    raw: dict[str, tuple[str, np.ndarray, np.ndarray, tuple[bytes, ...]]] = {}
    for cid, channel in channels.items():
        schema = schemas.get(channel.schema_id)
        if channel.topic.startswith(MESSAGES_PREFIX):
            if schema is None or schema.encoding != SchemaEncoding.Protobuf:
                raise RecordingError(f"{path}: channel {channel.topic!r} has no protobuf schema")
            msgs = sorted(messages.get(cid, []), key=lambda m: m.sequence)
            if [m.sequence for m in msgs] != list(range(len(msgs))):
                raise RecordingError(f"{path}: channel {channel.topic!r} has gaps in its message sequence numbers")
            raw[channel.topic] = (schema.name, np.array([m.log_time for m in msgs], dtype=np.int64),
                                  np.array([m.publish_time for m in msgs], dtype=np.int64),
                                  tuple(m.data for m in msgs))
            continue
        expected = {TOPIC_GEOMETRY: SCHEMA_GEOMETRY, TOPIC_NODES: SCHEMA_POINT_CLOUD,
                    TOPIC_SCENE: SCHEMA_SCENE_UPDATE}.get(channel.topic, SCHEMA_SIGNAL_BLOCK)
        if schema is None or schema.name != expected or schema.encoding != SchemaEncoding.Protobuf:
            raise RecordingError(f"{path}: channel {channel.topic!r} has schema "
                                 f"{schema.name if schema else None!r}, expected protobuf {expected!r}")
        msgs = sorted(messages.get(cid, []), key=lambda m: m.sequence)
        if [m.sequence for m in msgs] != list(range(len(msgs))):
            raise RecordingError(f"{path}: channel {channel.topic!r} has gaps in its message sequence numbers")
        by_topic[channel.topic] = (channel, msgs)

    geometry_msgs = by_topic.get(TOPIC_GEOMETRY, (None, []))[1]
    if len(geometry_msgs) != 1:
        raise RecordingError(f"{path}: {len(geometry_msgs)} messages on {TOPIC_GEOMETRY}, expected 1")
    try:
        geometry = _geometry_from_message(TrussGeometryMsg.FromString(geometry_msgs[0].data))
    except ValueError as e:
        raise RecordingError(f"{path}: invalid truss geometry ({e})") from e

    signals: dict[str, Signal] = {}
    for topic, (channel, msgs) in by_topic.items():
        if topic.startswith(RESERVED_PREFIX) or not msgs:
            continue
        signals[topic] = _concat_blocks(path, topic, msgs, channel.metadata.get("timeline", DEFAULT_TIMELINE))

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

    return Recording(
        path=path, library=header.library, metadata=metadata,
        attachments={n: a.data for n, a in attachments.items()},
        attachment_media_types={n: a.media_type for n, a in attachments.items()},
        geometry=geometry, signals=signals, frames=frames, message_count=n_messages, messages=raw)


def _check_summary_crc(f: Any, path: Path, size: int, footer: Footer) -> None:
    """Footer.summary_crc covers the summary section up to the footer's crc field."""
    if footer.summary_start == 0 or footer.summary_crc == 0:
        return
    f.seek(footer.summary_start)
    crc = zlib.crc32(f.read(size - _FOOTER_CRC_AND_MAGIC_B - footer.summary_start))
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


# --------------------------------------------------------------------------- recovery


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
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at the start)")
        reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=False, record_size_limit=None)
        records_iter = reader.records
        header: Header | None = None
        kept: list[Any] = []
        chunks, end, finished, lost = 0, len(_MCAP_MAGIC), False, ""
        while True:
            f.seek(end)
            head = f.read(_RECORD_HEAD_B)
            if not head:
                lost = f"nothing cut: the file ends at byte {end}, between two records{in_memory}"
                break
            if len(head) < _RECORD_HEAD_B:
                lost = f"a record cut in its first {len(head)} bytes at byte {end}{in_memory}"
                break
            opcode, length = head[0], int.from_bytes(head[1:], "little")
            name = _record_name(opcode)
            record_end = end + _RECORD_HEAD_B + length
            if opcode not in _DATA_OPCODES or (opcode == Opcode.HEADER) != (header is None):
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
                    f.seek(end + _RECORD_HEAD_B)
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
        raise _partial_exists(out, "recording")


def _write_records(source: Path, f: Any, header: Header, records: list[Any],
                   recovery: dict[str, str] | None) -> None:
    """Write ``records`` in order as a finished MCAP file, ids renumbered by the writer."""
    writer = _start_writer(f, profile=header.profile, library=header.library, chunk_size_b=DEFAULT_CHUNK_SIZE_B)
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

    recovery = {"source": partial.name, "source_size_b": str(report.file_size_b),
                "bytes_read_b": str(report.bytes_read_b), "chunks_recovered": str(report.chunks_recovered),
                "messages_recovered": str(report.messages_recovered), "messages_dropped": str(dropped),
                "lost": report.lost}
    if any(isinstance(r, Metadata) and r.name == RECOVERY_METADATA for r in records):
        recovery = None  # a recovered file recovered again keeps its first account
    _check_recovery_target(partial, out)
    tmp = _recovery_tmp(out)
    try:
        f = open(tmp, "xb")  # noqa: SIM115 (closed below)
    except FileExistsError:
        raise RecordingExistsError(f"{out}: {tmp.name} exists: another recovery of this path is running or "
                                   "was killed; delete it") from None
    except OSError as e:
        raise RecordingError(f"{out}: cannot create the recovered recording ({e.strerror})") from e
    try:
        _write_records(partial, f, scan.header, records, recovery)
    except BaseException:  # KeyboardInterrupt included: leave no half-written output behind
        f.close()
        tmp.unlink()  # safe: created by the exclusive open above
        raise
    f.close()
    try:
        _read_path(tmp)
    except RecordingError as e:
        tmp.unlink()  # safe: created by the exclusive open above
        raise RecordingError(f"{out}: the recovered file does not read back, removed ({e})") from e
    rename_finished(tmp, out)
    return report


def recover_main(partial: str | Path, out: str | Path) -> int:
    """``harness recover PARTIAL OUT.mcap``: recover, print the report, return the exit code.

    Expected errors (missing or foreign file, nothing to recover, ``out`` exists)
    print one line to stderr and return 2.

    Parameters
    ----------
    partial : the unfinished recording (``<stem>.partial.mcap``).
    out : the recovered recording to create.
    """
    try:
        report = recover_mcap(partial, out)
    except (RecordingError, OSError) as e:
        print(f"harness: error: {e}", file=sys.stderr)
        return 2
    print(report.describe())
    return 0
