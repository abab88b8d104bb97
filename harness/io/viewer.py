"""Opening a Rerun stream (save, spawn, serve, none) and managing the ``rerun`` server process.

What is logged to the stream is ``harness.io.view``'s business; this module only
decides where it goes: a .rrd file, a native viewer, or a ``rerun --serve-web`` server
bound to localhost (ports checked free, started, waited for, and stopped by
``Viewer.close``).

In ``"save"`` mode the .rrd is written as ``<stem>.partial.rrd``
(``harness.io.partial_files.partial_path``) and renamed to its final name only by
``Viewer.close``, after the stream is flushed and disconnected (which writes the
RRD footer and closes the file): a killed run leaves only the partial file. It
is not recovered; the view is rebuilt from the MCAP record (recovered with
``harness recover`` if need be) by ``harness replay --save``.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from harness.config import has_display
from harness.io.partial_files import partial_path, rename_finished

APPLICATION_ID = "moms_harness"
VIEWER_MODES = ("save", "spawn", "serve", "none")
#: Rerun's default ports (gRPC log server, web viewer over HTTP).
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
#: ``serve`` binds here only: the run's data is not exposed to the network.
LOCALHOST = "127.0.0.1"
#: ``serve``: memory the server keeps for viewers that connect late (Rerun's default).
DEFAULT_SERVER_MEMORY_LIMIT = "1GiB"
#: ``serve``: seconds to wait for the server to listen, and for it to stop.
SERVER_START_TIMEOUT_S = 20.0
SERVER_STOP_TIMEOUT_S = 5.0


class ViewerError(RuntimeError):
    """A viewer cannot be opened (no display, file exists, ...); the message says why."""


@dataclass(frozen=True, eq=False)
class Viewer:
    """An open Rerun stream and where it goes.

    Attributes
    ----------
    rec : the stream to log to; ``None`` in mode ``"none"``.
    mode : one of ``VIEWER_MODES``.
    url : ``"serve"``: the web-viewer URL to open; ``"spawn"``: the viewer's gRPC URL; else ``None``.
    rrd_path : ``"save"``: the .rrd file (its final name); else ``None``.
    server : ``"serve"``: the ``rerun`` server process (ended by ``close``); else ``None``.
    partial_path : ``"save"``: where the .rrd is written until ``close`` renames it
        to ``rrd_path`` (``harness.io.partial_files.partial_path``); else ``None``.
    """

    rec: rr.RecordingStream | None
    mode: str
    url: str | None
    rrd_path: Path | None
    server: subprocess.Popen | None = None
    partial_path: Path | None = None

    def close(self, *, publish: bool = True) -> None:
        """Flush and disconnect (finalizes a .rrd footer); ends a ``serve`` server.

        In ``"save"`` mode the stream's file sink is flushed and closed by
        ``disconnect``; only then is the finished file renamed from ``partial_path``
        to ``rrd_path`` (fsync, rename, fsync of the directory). If flushing fails the
        file stays at ``partial_path``. Closing again does nothing more.

        Parameters
        ----------
        publish : ``False`` deletes the partial .rrd instead of renaming it (a view
            that failed half-way, e.g. a replay that raised).
        """
        try:
            if self.mode != "none":  # a disabled stream has nothing to flush (Rerun warns on disconnect)
                self.rec.flush()
                self.rec.disconnect()  # ends the file sink: footer written, file closed
            if self.partial_path is not None and self.partial_path.exists():
                if publish:
                    rename_finished(self.partial_path, self.rrd_path)
                else:
                    self.partial_path.unlink()  # safe: this viewer's .partial.rrd (open_viewer refused an existing one)
        finally:
            if self.server is not None and self.server.poll() is None:
                self.server.terminate()
                try:
                    self.server.wait(timeout=SERVER_STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    self.server.kill()
                    self.server.wait()


def rerun_binary() -> str:
    """The ``rerun`` executable shipped with rerun-sdk (the ``rerun`` on PATH is a Python wrapper, and on PATH
    only in an activated environment); the tests use this lookup too."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli  # lazy: an optional module of rerun-sdk, only needed to serve

        bundled = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
        if bundled.is_file():
            return str(bundled)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("cannot serve: the rerun executable was not found (is rerun-sdk installed?)")
    return found


def _check_port_free(port: int, what: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # as servers bind: connections of a server that just stopped (TIME_WAIT) do not hold the port
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((LOCALHOST, port))
        except OSError as e:
            raise ViewerError(f"cannot serve: {what} port {port} on {LOCALHOST} is in use ({e.strerror})") from None


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((LOCALHOST, port)) == 0


def _start_server(grpc_port: int, web_port: int, server_memory_limit: str) -> subprocess.Popen:
    """``rerun --serve-web`` bound to localhost; waits until both ports accept connections."""
    _check_port_free(grpc_port, "gRPC")
    _check_port_free(web_port, "web viewer")
    log = tempfile.TemporaryFile()
    cmd = [rerun_binary(), "--serve-web", "--bind", LOCALHOST, "--port", str(grpc_port),
           "--web-viewer-port", str(web_port), "--server-memory-limit", server_memory_limit]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "RERUN_APP_ONLY": "true"})
    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while not (_port_open(grpc_port) and _port_open(web_port)):
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.seek(0)
            tail = log.read().decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
            log.close()
            raise ViewerError(f"cannot serve: rerun server did not start on ports {grpc_port}/{web_port} "
                              f"({tail[0]})")
        time.sleep(0.1)
    log.close()  # the server keeps its own descriptor
    return proc


def open_viewer(mode: str, *, rrd_path: str | Path | None = None, application_id: str = APPLICATION_ID,
                recording_id: str | None = None, blueprint: rrb.Blueprint | None = None,
                grpc_port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT,
                server_memory_limit: str = DEFAULT_SERVER_MEMORY_LIMIT) -> Viewer:
    """Open a Rerun stream.

    Parameters
    ----------
    mode : ``"save"`` (write ``rrd_path``, as ``partial_path(rrd_path)`` until
        ``Viewer.close``; never overwrites), ``"spawn"`` (start a
        native viewer; needs a display), ``"serve"`` (start ``rerun --serve-web``
        bound to 127.0.0.1: a gRPC server on ``grpc_port`` and the web viewer over
        HTTP on ``web_port``; prints the URL to open), ``"none"`` (logging disabled).
    rrd_path : the .rrd file for ``"save"``.
    application_id, recording_id : Rerun store identity (same id: the viewer merges).
    blueprint : default layout (``default_blueprint``).
    grpc_port, web_port : ports for ``"spawn"`` (``grpc_port`` only) and ``"serve"``.
    server_memory_limit : ``"serve"``: the server keeps this much for late viewers.

    Raises
    ------
    ValueError : unknown mode, or ``"save"`` without ``rrd_path``.
    ViewerError : ``rrd_path`` or its partial name exists, ``"spawn"`` without a
        display, ``"serve"`` ports in use or server not starting.
    """
    if mode not in VIEWER_MODES:
        raise ValueError(f"viewer mode {mode!r}: must be one of {VIEWER_MODES}")
    if mode == "save" and rrd_path is None:
        raise ValueError("viewer mode 'save' needs rrd_path")
    if mode == "spawn" and not has_display():
        raise ViewerError("cannot spawn a Rerun viewer: no display (DISPLAY/WAYLAND_DISPLAY unset); "
                          "use --save FILE.rrd and open it elsewhere, or --serve and a browser")
    path: Path | None = None
    tmp: Path | None = None
    if mode == "save":
        path = Path(rrd_path)
        tmp = partial_path(path)
        if path.exists():
            raise ViewerError(f"{path}: file exists; choose a new .rrd path or delete it")
        if tmp.exists():
            raise ViewerError(f"{path}: {tmp.name} exists, an unfinished .rrd of this path (was a run killed?); "
                              "delete it (the view can be rebuilt from the MCAP record with harness replay)")
        if not path.parent.is_dir():
            raise ViewerError(f"{path}: directory {path.parent} does not exist")
    server = _start_server(grpc_port, web_port, server_memory_limit) if mode == "serve" else None
    # mode "none": no stream at all. A disabled one warns ("Recording disabled - call to flush ignored")
    # when Rerun drops it, in every process that ran a case, and logs nothing anyway.
    rec = rr.RecordingStream(application_id, recording_id=recording_id) if mode != "none" else None
    viewer = Viewer(rec=rec, mode=mode, url=None, rrd_path=path, server=server, partial_path=tmp)
    try:
        if mode == "save":
            rec.save(tmp, default_blueprint=blueprint)
        elif mode == "spawn":
            rec.spawn(port=grpc_port, default_blueprint=blueprint)
            viewer = Viewer(rec=rec, mode=mode, url=f"rerun+http://{LOCALHOST}:{grpc_port}/proxy", rrd_path=None)
        elif mode == "serve":
            grpc_url = f"rerun+http://{LOCALHOST}:{grpc_port}/proxy"
            rec.connect_grpc(grpc_url, default_blueprint=blueprint)
            url = f"http://{LOCALHOST}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
            viewer = Viewer(rec=rec, mode=mode, url=url, rrd_path=None, server=server)
            print(f"Rerun web viewer: {url}", flush=True)
    except BaseException:
        viewer.close(publish=False)
        raise
    return viewer
