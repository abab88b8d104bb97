"""The served web viewer in a real browser: ``harness replay --serve`` and live ``serve`` logging.

Headless Chromium (Debian's ``chromium``, driven by Playwright's Python package) opens the URL
that ``serve`` prints and renders the viewer with WebGL2 on SwiftShader. Every oracle is read
from the page:

* the data arrived: the recording that the page's viewer holds (``window._handle.save_recording()``,
  read back with ``rerun.chunk.RrdReader``) has, per entity, exactly the rows of the .rrd that
  ``replay`` writes from the same MCAP file (for the live run, from the MCAP recorded beside it);
* the views are there and healthy: the viewer's state (``window._handle.viewer_state()``, a
  ``GetViewerStateResponse`` of Rerun's Viewer Control API, decoded below) has that recording
  active, nothing loading, the blueprint's 2-D truss view and the y, u and running-RMS time
  series, and no view reports a warning or an error; the viewer has not panicked, its log
  (``GetViewerLogs``) has no warning or error beyond those of a machine without network, and
  the page raised no exception;
* it was drawn: the screenshot has strain-coloured bars where the blueprint puts the truss, and
  coloured curves where it puts each plot (an empty view, or the loading page, has none).

Screenshots stay in the test's tmp dir; with ``HARNESS_UPDATE_DOCS=1`` the replay's is also
copied to ``docs/viewer.png``.
"""

from __future__ import annotations

import base64
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from conftest import rrd_rows
from harness.io.mcap_schema import TOPIC_U, TOPIC_W, TOPIC_Y
from harness.io.mcap_writer import McapRecorder
from harness.io.viewer import APPLICATION_ID, open_viewer
from harness.io.view import (
    ENTITY_TRUSS,
    LEGEND_OFFSET_BAYS,
    STRAIN_COLORMAP_RGB,
    TRUSS_ROW_SHARE,
    VIEW_METADATA,
    RunView,
    covariance_entity,
    default_blueprint,
    replay,
    truss_bounds,
)
from harness.sim.truss import TrussGeometry, normal_modes

pytestmark = pytest.mark.slow

#: The Debian binary itself: the /usr/bin/chromium wrapper script misbehaves under Playwright.
CHROMIUM = Path("/usr/lib/chromium/chromium")
#: No GPU here: WebGPU finds no adapter and the viewer falls back to WebGL2 on SwiftShader.
CHROMIUM_ARGS = ["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist"]
VIEWPORT = {"width": 1600, "height": 900}
REPO = Path(__file__).resolve().parents[3]
DOCS_PNG = REPO / "docs" / "viewer.png"

#: Each test ends within this many seconds, s (typical 20-30 s on 2 cores; the module < 150 s).
TEST_BUDGET_S = 65.0
POLL_S = 1.0
#: Synthetic run: sample period, s; duration, s; block length, s; pause between live blocks, s.
DT_S = 1e-3
DURATION_S = 5.0
BLOCK_S = 0.25
LIVE_PAUSE_S = 0.05
ANALYTIC = {TOPIC_Y: 0.5, TOPIC_U: 4.6}
TOPICS = (TOPIC_Y, TOPIC_U, TOPIC_W)

#: Viewer chrome at VIEWPORT, px, measured on Rerun 0.41: top bar and tab bar above the views,
#: the collapsed time panel below them, and each view's title bar.
CHROME_TOP_PX = 64
CHROME_BOTTOM_PX = 29
TITLE_BAR_PX = 29
#: Part of each plot panel, and of the truss's width, that is tested (their centre).
PANEL_CORE = 0.9
TRUSS_CORE_WIDTH = 0.5
#: A pixel is data-coloured if its channels spread by at least this much (the chrome is grey);
#: a panel counts as drawn from this many such pixels on (a legend alone has a few hundred).
SATURATION_MIN = 60
MIN_STRAIN_PIXELS = 300
MIN_CURVE_PIXELS = 1000

#: Viewer log lines that any headless browser without network shows.
KNOWN_LOG_LINES = ("Unhandled egui viewport command", "Failed to load examples", "Software rasterizer",
                   "No available adapters")
EXPECTED_VIEWS = {("2D", ENTITY_TRUSS), ("TimeSeries", TOPIC_Y), ("TimeSeries", TOPIC_U),
                  ("TimeSeries", covariance_entity(TOPIC_Y)), ("TimeSeries", covariance_entity(TOPIC_U))}

SERVE_CHILD = textwrap.dedent("""
    import sys
    from harness.cli import replay_main
    sys.exit(replay_main(sys.argv[1], serve=True, grpc_port=int(sys.argv[2]), web_port=int(sys.argv[3])))
""")

BYTES_TO_BASE64 = """(b) => { let s = ''; for (let i = 0; i < b.length; i += 32768)
    s += String.fromCharCode.apply(null, b.subarray(i, i + 32768)); return btoa(s); }"""
SAVE_RECORDING_JS = f"""() => {{ let b; try {{ b = window._handle.save_recording(); }} catch (e) {{ return null; }}
    return ({BYTES_TO_BASE64})(b); }}"""
VIEWER_STATE_JS = f"""() => (window._handle && window._handle.viewer_state)
    ? ({BYTES_TO_BASE64})(window._handle.viewer_state()) : null"""
#: ViewerControlRequest{get_viewer_logs: {}} (field 2, empty), answered within 10 s.
VIEWER_LOGS_JS = f"""async () => ({BYTES_TO_BASE64})(await Promise.race([
    window._handle.viewer_control(new Uint8Array([0x12, 0x00])),
    new Promise((_, reject) => setTimeout(() => reject(new Error('no answer to get_viewer_logs')), 10000))]))"""


# --------------------------------------------------------------------------- protobuf, by hand


def _varint(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return value, i


def proto_fields(b: bytes) -> list[tuple[int, int | bytes]]:
    """(field number, value) of a protobuf message: varints as int, length-delimited as bytes."""
    out, i = [], 0
    while i < len(b):
        key, i = _varint(b, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(b, i)
        elif wire == 2:
            n, i = _varint(b, i)
            value, i = b[i:i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = b[i:i + n], i + n
        else:
            raise ValueError(f"protobuf wire type {wire} not expected")
        out.append((field, value))
    return out


def _get(fields, number, default=None):
    return next((v for f, v in fields if f == number), default)


def _text(fields, number) -> str:
    return _get(fields, number, b"").decode()


def viewer_state(b: bytes) -> dict:
    """The parts of a ``GetViewerStateResponse`` that the tests read.

    Field numbers of Rerun's ``rerun/v1alpha1/viewer_control.proto``: 2 active_store_id;
    3 recordings {1 store_id, 2 timelines {1 timeline {1 name}, 3 time_range {1 start, 2 end}}};
    5 views {2 class, 3 name, 4 origin, 6 reports {1 severity, 2 summary}}; 7 loading {2 status}.
    """
    top = proto_fields(b)
    recordings = {}
    for rec in (proto_fields(v) for f, v in top if f == 3):
        timelines = {}
        for tl in (proto_fields(v) for g, v in rec if g == 2):
            span = _get(tl, 3)
            timelines[_text(proto_fields(_get(tl, 1, b"")), 1)] = (
                None if span is None else (_get(proto_fields(span), 1, 0), _get(proto_fields(span), 2, 0)))
        recordings[_text(rec, 1)] = timelines
    views = [{"class": _text(v, 2), "name": _text(v, 3), "origin": _text(v, 4),
              "reports": [(_text(proto_fields(r), 1), _text(proto_fields(r), 2)) for g, r in v if g == 6]}
             for v in (proto_fields(v) for f, v in top if f == 5)]
    return {"active": _text(top, 2), "recordings": recordings, "views": views,
            "loading": [_text(proto_fields(v), 2) for f, v in top if f == 7]}


def viewer_logs(b: bytes) -> list[tuple[str, str, str]]:
    """(level, target, message) of a ``ViewerControlResponse{get_viewer_logs}``."""
    entries = proto_fields(_get(proto_fields(b), 2, b""))
    return [(_text(proto_fields(e), 2), _text(proto_fields(e), 3), _text(proto_fields(e), 4))
            for f, e in entries if f == 1]


# --------------------------------------------------------------------------- data


def synthetic_run(truss, *, seed: int = 20261216) -> dict[str, np.ndarray]:
    """A plausible closed loop without simulation: the three lowest modes, slowly modulated.

    q = Phi_3 eta (m); y = C_vel Phi_3 eta_dot scaled to RMS |y| = 0.5 m/s, plus sensor noise;
    u = -8 y_collocated + noise (RMS |u| about 4.6 N); w white (N). Sampled every DT_S s.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(DURATION_S / DT_S))) * DT_S
    omega, phi = normal_modes(truss.M, truss.K)
    n = 3
    amp = 1.0 + 0.3 * np.sin(2 * np.pi * rng.uniform(0.2, 0.5, n) * t[:, None] + rng.uniform(0, 2 * np.pi, n))
    phase = omega[:n] * t[:, None] + rng.uniform(0, 2 * np.pi, n)
    q = (amp * np.sin(phase) / omega[:n]) @ phi[:, :n].T
    y = (amp * np.cos(phase)) @ (truss.C_vel @ phi[:, :n]).T
    scale = 0.5 / np.sqrt(np.mean(np.sum(y ** 2, axis=1)))
    y = scale * y + 0.02 * rng.standard_normal(y.shape)
    n_u = len(truss.actuator_names)
    return {"t": t, "q": scale * q, "y": y, "u": -8.0 * y[:, :n_u] + 2.0 * rng.standard_normal((t.size, n_u)),
            "w": 2.0 * rng.standard_normal((t.size, n_u))}


def log_run(truss, data: dict, mcap: Path, view: RunView, *, pause_s: float = 0.0) -> None:
    """Record ``data`` to ``mcap`` and log it through ``view`` block by block, as a closed-loop case does."""
    columns = {TOPIC_Y: ("y", truss.sensor_names, "m/s"), TOPIC_U: ("u", truss.actuator_names, "N"),
               TOPIC_W: ("w", [f"w_{a[2:]}" for a in truss.actuator_names], "N")}
    block = int(round(BLOCK_S / DT_S))
    with McapRecorder(mcap, geometry=view.geometry) as rec:
        for a in range(0, data["t"].size, block):
            t = data["t"][a:a + block]
            for topic, (key, names, unit) in columns.items():
                rec.add_signal_block(topic, t, data[key][a:a + block], names=list(names), units=unit)
                view.log_signal(topic, t, data[key][a:a + block], names=list(names), units=unit)
            rec.add_truss_frames(t, data["q"][a:a + block])
            view.log_truss(t, data["q"][a:a + block], u=data["u"][a:a + block])
            time.sleep(pause_s)
        view.flush()
        rec.add_metadata(VIEW_METADATA, view.view_metadata())


@pytest.fixture(scope="module")
def data(truss):
    return synthetic_run(truss)


# --------------------------------------------------------------------------- browser


def _missing(what: str) -> None:
    if os.environ.get("CI"):  # .ci/run installs both: missing there is a failure, not a skip
        pytest.fail(f"{what} missing")
    pytest.skip(f"{what} missing")


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright (pip install -e '.[test]')")
    if not CHROMIUM.exists():
        _missing(f"{CHROMIUM} (apt-get install chromium)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, timeout=30_000)
        try:
            yield b
        finally:
            b.close()


def free_ports(n: int) -> list[int]:
    """n distinct free localhost ports (held together while chosen, so that they differ)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def read_line(proc: subprocess.Popen, deadline: float) -> str:
    """The child's next stdout line, or AssertionError at the deadline."""
    ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
    assert ready, "no line from the serving process in time"
    return proc.stdout.readline()


def panel_px(name: str, geometry: TrussGeometry) -> tuple[int, int, int, int]:
    """The part of a view that is tested, (x0, y0, x1, y1) px at VIEWPORT, from ``default_blueprint``'s
    layout: the truss across the top (TRUSS_ROW_SHARE), then y | RMS y and u | RMS u.

    For the truss, only its bars: the 2-D view fits ``truss_bounds`` to the panel's height (the
    panel is wider than the bounds), so the rows from the bounds' top to half-way down to the
    colour bar hold the bars and not the legend.
    """
    w, h = VIEWPORT["width"], VIEWPORT["height"]
    top, height = CHROME_TOP_PX, h - CHROME_TOP_PX - CHROME_BOTTOM_PX
    split = top + TRUSS_ROW_SHARE * height
    if name == "truss":
        b0, b1 = truss_bounds(geometry).range.as_arrow_array().field("y_range")[0].as_py()  # as the blueprint sends it
        below_bars = (LEGEND_OFFSET_BAYS / 2.0 * geometry.bay_length_m - b0) / (b1 - b0)  # lowest chord at y = 0
        content = split - (top + TITLE_BAR_PX)
        return (int(w * (1 - TRUSS_CORE_WIDTH) / 2), int(top + TITLE_BAR_PX),
                int(w * (1 + TRUSS_CORE_WIDTH) / 2), int(top + TITLE_BAR_PX + below_bars * content))
    row = {"y": 0, "rms y": 0, "u": 1, "rms u": 1}[name]
    col = 1 if name.startswith("rms") else 0
    half = (h - CHROME_BOTTOM_PX - split) / 2.0
    x0, x1, y0, y1 = col * w / 2, (col + 1) * w / 2, split + row * half + TITLE_BAR_PX, split + (row + 1) * half
    mx, my = (x1 - x0) * (1 - PANEL_CORE) / 2, (y1 - y0) * (1 - PANEL_CORE) / 2
    return int(x0 + mx), int(y0 + my), int(x1 - mx), int(y1 - my)


def drawn_pixels(png: Path, geometry: TrussGeometry) -> dict[str, int]:
    """Data-coloured pixels per view: bars towards either end of the strain map in the truss,
    saturated curve colours in the plots."""
    import matplotlib.image

    img = (matplotlib.image.imread(png)[..., :3] * 255).astype(int)
    out = {}
    for name in ("truss", "y", "rms y", "u", "rms u"):
        x0, y0, x1, y1 = panel_px(name, geometry)
        core = img[y0:y1, x0:x1]
        r, g, b = core[..., 0], core[..., 1], core[..., 2]
        if name == "truss":
            blue, red = STRAIN_COLORMAP_RGB[0], STRAIN_COLORMAP_RGB[2]
            out[name] = int(np.sum((b - r > SATURATION_MIN) & (b > 0.6 * blue[2]))
                            + np.sum((r - b > SATURATION_MIN) & (r > 0.6 * red[0]) & (g < 0.6 * r)))  # not the orange arrows
        else:
            out[name] = int(np.sum(core.max(axis=-1) - core.min(axis=-1) > SATURATION_MIN))
    return out


def is_drawn(counts: dict[str, int]) -> bool:
    return all(n >= (MIN_STRAIN_PIXELS if k == "truss" else MIN_CURVE_PIXELS) for k, n in counts.items())


class ViewerPage:
    """A browser page on the served viewer, and the exceptions it raised."""

    def __init__(self, browser, url: str):
        self.page = browser.new_page(viewport=VIEWPORT)
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(url, timeout=30_000)

    def state(self) -> dict | None:
        raw = self.page.evaluate(VIEWER_STATE_JS)
        return None if raw is None else viewer_state(base64.b64decode(raw))

    def wait_for_recording(self, store_id: str, deadline: float) -> None:
        """Until the viewer shows ``store_id``: the app started and the first data arrived."""
        state = None
        while time.monotonic() < deadline:
            state = self.state()
            if state is not None and state["active"] == store_id:
                return
            time.sleep(POLL_S)
        raise AssertionError(f"the viewer never showed {store_id}; last state: {state}")

    def wait_for_rows(self, store_id: str, expected: dict, end_ns: int, scratch: Path, deadline: float) -> dict:
        """Until the page's recording holds exactly the ``expected`` rows per entity and its
        ``sim_time`` ends at ``end_ns``; returns the viewer state then."""
        rows, state = {}, None
        while time.monotonic() < deadline:
            state = self.state()
            timelines = (state or {}).get("recordings", {}).get(store_id, {})
            if state and state["active"] == store_id and not state["loading"] \
                    and (timelines.get("sim_time") or (0, -1))[1] == end_ns:
                raw = self.page.evaluate(SAVE_RECORDING_JS)
                if raw is not None:
                    scratch.write_bytes(base64.b64decode(raw))
                    rows = rrd_rows(scratch)
                    if rows == expected:
                        return state
            time.sleep(POLL_S)
        raise AssertionError(f"the page's recording never held all rows: {rows} != {expected}; state: {state}")

    def wait_until_drawn(self, png: Path, geometry: TrussGeometry, deadline: float) -> dict[str, int]:
        """Screenshots until every view is drawn (or the deadline); the last one's pixel counts."""
        while True:
            self.page.screenshot(path=str(png))
            counts = drawn_pixels(png, geometry)
            if is_drawn(counts) or time.monotonic() > deadline:
                return counts
            time.sleep(POLL_S)

    def logs(self) -> list[tuple[str, str, str]]:
        return viewer_logs(base64.b64decode(self.page.evaluate(VIEWER_LOGS_JS)))

    def panicked(self) -> bool:
        return bool(self.page.evaluate("() => window._handle.has_panicked()"))


def check_viewer(page: ViewerPage, store_id: str, counts: dict[str, int]) -> None:
    """What both modes must show (see the module docstring)."""
    state = page.state()
    assert state["active"] == store_id and not state["loading"], state
    assert EXPECTED_VIEWS <= {(v["class"], v["origin"]) for v in state["views"]}, state["views"]
    assert [v for v in state["views"] if v["reports"]] == [], "views report warnings or errors"
    assert not page.panicked()
    unexpected = [e for e in page.logs() if e[0] in ("WARN", "ERROR") and not any(k in e[2] for k in KNOWN_LOG_LINES)]
    assert unexpected == [], unexpected
    assert page.errors == [], page.errors
    assert is_drawn(counts), counts


# --------------------------------------------------------------------------- tests


def test_replay_serve_in_browser(browser, truss, geometry, data, tmp_path):
    """``harness replay FILE.mcap --serve``: the page shows the whole recording, drawn, without errors."""
    deadline = time.monotonic() + TEST_BUDGET_S
    mcap = tmp_path / "case.mcap"
    scratch = rr.RecordingStream(APPLICATION_ID, recording_id="scratch")
    scratch.memory_recording()  # the view only fixes the scales recorded as view metadata
    log_run(truss, data, mcap, RunView(scratch, geometry, analytic_rms=ANALYTIC))
    expected = rrd_rows(replay(mcap, mode="save", rrd_path=tmp_path / "replay.rrd").rrd_path)
    end_ns = int(round(data["t"][-1] * 1e9))
    grpc_port, web_port = free_ports(2)
    proc = subprocess.Popen([sys.executable, "-c", SERVE_CHILD, str(mcap), str(grpc_port), str(web_port)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO), "RERUN_ANALYTICS": "0"},
                            start_new_session=True,  # so that its rerun server can be ended with it, by group id
                            # a background shell's job inherits SIGINT ignored, which signals_cancel respects
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = read_line(proc, deadline)  # printed once the server listens, before the data is sent
        assert line.startswith(f"Rerun web viewer: http://127.0.0.1:{web_port}/?url="), line
        page = ViewerPage(browser, line.split(": ", 1)[1].strip())
        store_id = f"Recording:{APPLICATION_ID}:{mcap.stem}"
        page.wait_for_rows(store_id, expected, end_ns, tmp_path / "page.rrd", deadline)
        png = tmp_path / "viewer_replay.png"
        check_viewer(page, store_id, page.wait_until_drawn(png, geometry, deadline))
        if os.environ.get("HARNESS_UPDATE_DOCS") == "1":
            shutil.copyfile(png, DOCS_PNG)
        page.page.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == 0
    assert not port_open(web_port) and not port_open(grpc_port)  # the server was stopped with it


def test_live_serve_in_browser(browser, truss, geometry, data, tmp_path):
    """``--rerun serve``: blocks logged while the page watches all arrive and are drawn, and the page
    then holds the rows of the replay of the MCAP recorded beside the live view."""
    deadline = time.monotonic() + TEST_BUDGET_S
    grpc_port, web_port = free_ports(2)
    store_id = f"Recording:{APPLICATION_ID}:live"
    viewer = open_viewer("serve", grpc_port=grpc_port, web_port=web_port, recording_id="live",
                         blueprint=default_blueprint(geometry, list(TOPICS)))
    try:
        page = ViewerPage(browser, viewer.url)
        view = RunView(viewer.rec, geometry, analytic_rms=ANALYTIC)  # logs the static geometry at once
        page.wait_for_recording(store_id, deadline)  # the page is connected: the run streams from here
        mcap = tmp_path / "live.mcap"
        log_run(truss, data, mcap, view, pause_s=LIVE_PAUSE_S)
        viewer.rec.flush()
        expected = rrd_rows(replay(mcap, mode="save", rrd_path=tmp_path / "replay.rrd").rrd_path)
        page.wait_for_rows(store_id, expected, int(round(data["t"][-1] * 1e9)), tmp_path / "page.rrd", deadline)
        check_viewer(page, store_id, page.wait_until_drawn(tmp_path / "viewer_live.png", geometry, deadline))
        page.page.close()
    finally:
        viewer.close()
    assert viewer.server.poll() is not None and not port_open(web_port) and not port_open(grpc_port)
