"""Cancelling a run with SIGINT or SIGTERM, between blocks, so its files are closed whole.

The one signal mechanism of the harness. ``signals_cancel`` turns the first
SIGINT (Ctrl-C) or SIGTERM into a request on a ``CancelToken``; nothing is
raised from the handler, so no write (MCAP, Rerun, npz) is ever cut in half.
The long loops (``harness.sim.closed_loop.simulate``,
``harness.sim.impulse.simulate_impulses``, the ``replay --serve`` wait) take
the token and call ``CancelToken.check()`` between blocks, which raises
``Cancelled``; the ``with`` blocks around them (``McapRecorder``, ``RunView``)
then finish their files on the way out. A second signal raises
``KeyboardInterrupt`` at once, wherever it lands (abort without cleanup, like a
second Ctrl-C elsewhere).

``Cancelled`` is a ``KeyboardInterrupt``, so every ``except KeyboardInterrupt``
path (the CLI's exit 130, the manifest's ``"incomplete"``) handles both.
There is no module-level state: the token is an object passed explicitly.

Usage::

    with signals_cancel() as token:
        with McapRecorder(path, geometry=g) as rec:
            simulate(..., on_block=write_to(rec), cancel=token)  # raises Cancelled between blocks
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import TypeVar

T = TypeVar("T")

#: Signals that cancel a run: Ctrl-C and the polite kill (``kill``, ``timeout``, batch schedulers).
CANCEL_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: How often a main thread waiting for ``call_interruptible`` looks at its token, s.
WAIT_SLICE_S = 0.05
#: Line printed to stderr on the first signal.
CANCEL_MESSAGE = "harness: {name}: cancelling after the current block (signal again to abort)"


def signal_name(signum: int) -> str:
    """``"SIGINT"`` for 2, ...; ``"signal <n>"`` for numbers Python has no name for.

    Parameters
    ----------
    signum : signal number.
    """
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class Cancelled(KeyboardInterrupt):  # noqa: N818 (reads as what happened, like KeyboardInterrupt)
    """A run was cancelled by SIGINT or SIGTERM (or programmatically).

    Raised by ``CancelToken.check``; a ``KeyboardInterrupt``, so existing
    interrupt handling (exit 130, manifest ``"incomplete"``) applies unchanged.

    Parameters
    ----------
    message : what cancelled the run, e.g. ``"signal SIGTERM"``.
    signum : the signal number, or ``None`` if unknown.
    """

    def __init__(self, message: str, signum: int | None = None):
        super().__init__(message)
        self.signum = signum


class CancelToken:
    """Set once by the first SIGINT/SIGTERM (or ``cancel()``); long loops call ``check()`` between blocks.

    Setting it is one attribute store, safe from a signal handler or another
    thread; the first request wins (later ones do not change ``signum``).
    """

    def __init__(self) -> None:
        self._signum: int | None = None
        self._immediate = 0

    def __repr__(self) -> str:
        state = f"requested by {signal_name(self._signum)}" if self.requested else "not requested"
        return f"CancelToken({state})"

    @property
    def requested(self) -> bool:
        """True once a cancellation was requested."""
        return self._signum is not None

    @property
    def signum(self) -> int | None:
        """The signal that requested the cancellation (``SIGINT`` for ``cancel()``), or ``None``."""
        return self._signum

    def cancel(self, signum: int = signal.SIGINT) -> None:
        """Request cancellation; the next ``check()`` raises ``Cancelled``.

        Parameters
        ----------
        signum : the signal to report as the cause; a valid signal number.

        Raises
        ------
        ValueError : ``signum`` is not a signal number of this platform.
        """
        if signum not in signal.valid_signals():
            raise ValueError(f"signum = {signum!r}: must be a signal number in signal.valid_signals(), "
                             "e.g. signal.SIGINT or signal.SIGTERM")
        if self._signum is None:
            self._signum = int(signum)

    @contextlib.contextmanager
    def immediate(self) -> Iterator[None]:
        """Within the block, a signal raises ``Cancelled`` at once (``signals_cancel``'s handler).

        For work whose every write is atomic with its own cleanup (``harness.io.rundir.write_text``,
        the figures' temporary-and-rename): an exception anywhere in it leaves no file half
        written, so there is no block boundary to wait for. Checks once on entry.
        """
        self.check()
        self._immediate += 1
        try:
            yield
        finally:
            self._immediate -= 1

    @property
    def in_immediate(self) -> bool:
        """Whether a signal now raises at once (inside ``immediate()``)."""
        return self._immediate > 0

    def check(self) -> None:
        """Return if no cancellation was requested, else raise ``Cancelled``.

        Raises
        ------
        Cancelled : naming the signal, e.g. ``Cancelled("signal SIGTERM")``.
        """
        if self._signum is not None:
            raise Cancelled(f"signal {signal_name(self._signum)}", self._signum)


def _say(line: str) -> None:
    # Best effort: the handler may run while the main thread is inside a write to
    # stderr (a buffered writer then refuses a reentrant call); the token is set anyway.
    try:
        print(line, file=sys.stderr, flush=True)
    except (AttributeError, OSError, RuntimeError, ValueError):
        pass


@contextlib.contextmanager
def signals_cancel(token: CancelToken | None = None) -> Iterator[CancelToken]:
    """Within the block, the first SIGINT or SIGTERM sets the token; a second one raises ``KeyboardInterrupt``.

    The first signal prints one line to stderr and only sets the token: the long
    loops stop at their next ``check()`` and close their files whole. A second
    signal (or any signal once the token was already cancelled) raises
    ``KeyboardInterrupt`` at once: abort without cleanup, like a second Ctrl-C.
    The previous handlers are restored on exit. Blocks may nest (pass the outer
    token to share it). Signals that were ignored on entry (``SIG_IGN``, e.g.
    under ``nohup``) stay ignored, and handlers installed from C (which Python
    could not restore) are left alone. Outside the main thread (Python runs
    signal handlers only there) it installs nothing and yields the token.

    Parameters
    ----------
    token : the token to set; default a new one.

    Yields
    ------
    The token (pass it to the long loops as ``cancel=``).
    """
    token = CancelToken() if token is None else token
    if threading.current_thread() is not threading.main_thread():
        yield token
        return

    def handler(signum: int, _frame: FrameType | None) -> None:
        if token.requested:
            raise KeyboardInterrupt(f"signal {signal_name(signum)} after cancelling: aborted")
        token.cancel(signum)
        _say(CANCEL_MESSAGE.format(name=signal_name(signum)))
        if token.in_immediate:
            token.check()

    previous = {}
    try:
        for sig in CANCEL_SIGNALS:
            old = signal.getsignal(sig)
            if old is None or old == signal.SIG_IGN:
                continue
            previous[sig] = old
            signal.signal(sig, handler)
        yield token
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def call_interruptible(fn: Callable[..., T], /, *args: object, cancel: CancelToken | None, **kwargs: object) -> T:
    """``fn(*args, **kwargs)`` on a daemon thread; raise ``Cancelled`` within ``WAIT_SLICE_S`` of a cancellation.

    For work that writes nothing (pure computation: a stage, parsing, a connection attempt) and
    may sit for seconds in one C call (LAPACK, BLAS), where no ``check()`` can run: the calling
    thread waits in slices and looks at the token. On a cancellation the thread is abandoned:
    its result is dropped and it ends with the computation or with the process (it is a
    daemon). Exceptions of ``fn`` are re-raised in the caller. Without a token, ``fn`` runs here.

    Parameters
    ----------
    fn : the computation; it must not write files.
    *args, **kwargs : its arguments.
    cancel : the token to watch (``None``: call ``fn`` directly).

    Returns
    -------
    What ``fn`` returned.
    """
    if cancel is None:
        return fn(*args, **kwargs)
    cancel.check()
    out: dict[str, object] = {}
    done = threading.Event()

    def target() -> None:
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 (handed to the caller)
            out["error"] = exc
        finally:
            done.set()

    threading.Thread(target=target, name=f"interruptible-{getattr(fn, '__name__', 'call')}", daemon=True).start()
    while not done.wait(WAIT_SLICE_S):
        cancel.check()
    if "error" in out:
        raise out["error"]  # type: ignore[misc]
    return out["value"]  # type: ignore[return-value]
