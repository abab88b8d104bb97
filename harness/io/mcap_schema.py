"""MCAP format of a harness run: constants, topics, protobuf schemas, the geometry message, frame choice.

MCAP is the record, Rerun is a view: everything ``harness.io.view`` draws is rebuilt
from what ``harness.io.mcap_writer`` writes in this format. Signals are stored in
blocks, one protobuf message per block of samples (``moms_harness.SignalBlock``),
because one message per 1 kHz sample would cost as much as the simulation itself.
The truss geometry (``harness.sim.truss.TrussGeometry``) is one
``moms_harness.TrussGeometry`` message. Decimated truss frames are stored three ways:
exactly, as a ``SignalBlock`` of nodal displacements on ``/truss/q`` (what
``harness.io.mcap_reader.read_recording`` returns), and for other tools (Foxglove,
``rerun file.mcap``) as ``foxglove.PointCloud`` node positions on ``/truss/nodes``
and ``foxglove.SceneUpdate`` bars (LINE_LIST) on ``/truss/scene``, in the world x-z
plane (y = 0).

File layout: zstd chunks, chunk CRCs and a data-section CRC, summary with chunk,
message, metadata and attachment indexes. A metadata record named
``FORMAT_METADATA`` marks files written in this format; ``read_recording`` rejects
files without it. Times: ``log_time`` of a block is its first sample time in ns of
simulation time (not wall time), so a run starts near 0.

The modules: ``mcap_writer`` (``McapRecorder``), ``mcap_reader`` (``read_recording``),
``mcap_recovery`` (``recover_mcap``: a finished file from a killed writer's partial one),
``partial_files`` (the partial and final names of files being written).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.opcode import Opcode

from harness.sim.truss import TrussGeometry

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

#: Nanoseconds per second (MCAP times are integer ns).
NS_PER_S = 1_000_000_000
#: Tolerance on ``t * rate`` when deciding the frame tick of a sample, in
#: ticks: keeps a sample at exactly k/rate (up to rounding) on tick k.
_TICK_TOLERANCE = 1e-9
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Footer record tail: summary_crc (4 bytes) then the closing magic.
FOOTER_CRC_AND_MAGIC_B = 4 + len(MCAP_MAGIC)
#: Record framing: opcode (1 byte) and body length (8 bytes).
RECORD_HEAD_B = 1 + 8
#: Footer body: summary_start, summary_offset_start (8 bytes each), summary_crc (4 bytes).
FOOTER_BODY_B = 8 + 8 + 4
#: Records that may appear in the data section (before DataEnd) of a recording.
DATA_OPCODES = frozenset({Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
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


# --------------------------------------------------------------------------- geometry and frames


def geometry_message(g: TrussGeometry) -> Any:
    """The ``moms_harness.TrussGeometry`` message of ``g`` (node x, z columns as two lists, bars as two)."""
    return TrussGeometryMsg(
        node_names=g.node_names, node_x_m=g.node_xy[:, 0].tolist(), node_z_m=g.node_xy[:, 1].tolist(),
        bar_node_i=g.bars[:, 0].tolist(), bar_node_j=g.bars[:, 1].tolist(), dof_names=g.dof_names,
        dof_node=g.dof_node.tolist(), dof_dir=g.dof_dir.tolist(), actuator_names=g.actuator_names,
        actuator_dof=g.actuator_dof.tolist(), sensor_names=g.sensor_names, sensor_dof=g.sensor_dof.tolist(),
        bay_length_m=g.bay_length_m)


def geometry_from_message(m: Any) -> TrussGeometry:
    """The geometry in a ``moms_harness.TrussGeometry`` message, validated (``ValueError`` if inconsistent)."""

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
