"""Writing a harness run's MCAP record: ``McapRecorder`` (format in ``harness.io.mcap_schema``).

The file is written under its partial name and renamed when finished
(``harness.io.partial_files``, crash consistency). The recorder writes a first chunk at
once (schemas, the fixed channels, the geometry), so any file that got past the
constructor can be recovered (``harness.io.mcap_recovery``).

Interrupts: ``McapRecorder.__exit__`` finishes the file (summary, indexes,
footer) however the ``with`` block is left, by an exception too
(``KeyboardInterrupt`` and ``harness.cancel.Cancelled`` included). The recorder
installs no signal handlers. Run it inside ``harness.cancel.signals_cancel``:
there the first SIGINT/SIGTERM only sets a flag, so no write is cut in half,
and the loop feeding the recorder stops between blocks (``CancelToken.check``),
leaving a file that holds every block handed over. A ``KeyboardInterrupt``
raised inside a write (a Ctrl-C outside ``signals_cancel``, or a second signal
within it) can leave the last chunk unreadable.
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from harness.io.mcap_schema import (
    DEFAULT_CHUNK_SIZE_B, DEFAULT_FRAME_RATE_HZ, DEFAULT_LIBRARY, DEFAULT_TIMELINE, FORMAT_METADATA, FORMAT_NAME,
    FORMAT_VERSION, MESSAGES_PREFIX, NS_PER_S, RESERVED_PREFIX, SCENE_BAR_RGBA, SCENE_BAR_THICKNESS_M,
    SCENE_ENTITY_ID, SCHEMA_GEOMETRY, SCHEMA_POINT_CLOUD, SCHEMA_SCENE_UPDATE, SCHEMA_SIGNAL_BLOCK, TOPIC_FRAMES_Q,
    TOPIC_GEOMETRY, TOPIC_NODES, TOPIC_SCENE, WORLD_FRAME, FrameDecimator, RecordingError, SignalBlockMsg,
    TrussGeometryMsg, geometry_message)
from harness.io.partial_files import create_partial, partial_path, rename_finished
from harness.sim.truss import TrussGeometry

#: What a topic looks like: ``/a/b`` (letters, digits, ``_``, ``-``).
_TOPIC_RE = re.compile(r"^(/[A-Za-z0-9_\-]+)+$")


def start_writer(f: Any, *, profile: str, library: str, chunk_size_b: int) -> Writer:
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
    return int(round(t_s * NS_PER_S))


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
        self._file = create_partial(self.path, "recording")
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
            self._writer = start_writer(self._file, profile="", library=library, chunk_size_b=chunk_size_b)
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
            self._write(self._fixed_channels[TOPIC_GEOMETRY], 0, geometry_message(geometry).SerializeToString())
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
            sec, nsec = divmod(t_ns, NS_PER_S)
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
