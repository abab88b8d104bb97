"""What the user sees of an error: one line, never a traceback.

Expected errors (a bad value, an unusable directory or file, the environment refusing:
permissions, a full disk, no memory) are one line ``harness: error: ...``. Anything else
is a defect of this program: its traceback goes to a log file and the user gets one line
naming the error and that file (``unexpected``).
"""

from __future__ import annotations

import datetime as _dt
import os
import tempfile
import traceback
from pathlib import Path

from harness.config import ConfigError
from harness.io.codec import CodecError
from harness.io.mcap_schema import RecordingError
from harness.io.rundir import RunDirError, as_disk_full
from harness.io.viewer import ViewerError
from harness.limits import LimitError

#: Errors whose message is the whole story (each names the value and what is valid).
EXPECTED_ERRORS = (ConfigError, RunDirError, CodecError, LimitError, RecordingError, ViewerError)
#: Where the tracebacks of unexpected errors go (``$HARNESS_LOG_DIR`` overrides it).
LOG_DIR = Path(tempfile.gettempdir()) / "moms-harness"
LOG_DIR_VARIABLE = "HARNESS_LOG_DIR"


def expected_line(exc: BaseException, *, path: str | Path = ".") -> str | None:
    """The one line for an expected error, or ``None`` if ``exc`` is unexpected.

    Parameters
    ----------
    exc : the error.
    path : the output the command was writing (named when a full disk does not say which file).
    """
    if isinstance(exc, EXPECTED_ERRORS):
        return f"harness: error: {exc}"
    if (full := as_disk_full(exc, path)) is not None:
        return f"harness: error: {full}"
    if isinstance(exc, MemoryError):
        return ("harness: error: out of memory; use a smaller configuration (shorter records, fewer Hankel "
                "blocks, a lower ERA order)")
    if isinstance(exc, OSError) and exc.strerror:  # the environment refused: permissions, read-only, missing
        where = f" {exc.filename}" if exc.filename else ""
        return f"harness: error: {exc.strerror}:{where}"
    return None


def unexpected(exc: BaseException, *, argv: list[str] | None = None) -> str:
    """Write the traceback of an unexpected error to a new log file; return the one line naming it.

    Parameters
    ----------
    exc : the error.
    argv : the command's arguments (written to the log).
    """
    text = "".join(traceback.format_exception(exc))
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    d = Path(os.environ.get(LOG_DIR_VARIABLE) or LOG_DIR)
    try:
        d.mkdir(parents=True, exist_ok=True)
        log = d / f"error-{stamp}-{os.getpid()}.log"
        with open(log, "x") as f:
            f.write(f"harness {' '.join(argv or [])}\n{text}")
        where = f"the traceback is in {log}"
    except OSError as e:
        where = f"the traceback could not be written ({e.strerror})"
    msg = str(exc).splitlines()[0] if str(exc) else ""
    return f"harness: internal error: {type(exc).__name__}: {msg[:300]}; {where}; please report it"
