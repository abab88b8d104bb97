"""Progress of long steps: flushed lines in a log file, a bar with an ETA on a terminal.

``Reporter.line`` writes one line and flushes it, so a redirected log shows progress as
it happens (and keeps it if the process is killed). ``Reporter.counter`` reports a
count toward a total: on a terminal as a ``tqdm`` bar (rate and ETA); elsewhere as a
line every ``LINE_EVERY_S`` seconds and at the end, with the rate and the ETA.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from typing import TextIO

from tqdm import tqdm

#: Seconds between progress lines of a counter when the output is not a terminal.
LINE_EVERY_S = 5.0


class Reporter:
    """Where progress goes.

    Parameters
    ----------
    write : writes one line (default: print to ``stream`` and flush).
    stream : the output stream; a terminal gets bars.
    bars : force bars on or off (default: whether ``stream`` is a terminal).
    prefix : put before every line and counter description (indentation).
    """

    def __init__(self, write: Callable[[str], None] | None = None, *, stream: TextIO | None = None,
                 bars: bool | None = None, prefix: str = "") -> None:
        self._stream = stream if stream is not None else sys.stdout
        self._write = write
        self._bars = bars if bars is not None else (write is None and self._stream.isatty())
        self._prefix = prefix

    def indented(self, prefix: str = "  ") -> Reporter:
        """The same reporter with ``prefix`` added before its lines.

        Parameters
        ----------
        prefix : added to the current prefix.
        """
        return Reporter(self._write, stream=self._stream, bars=self._bars, prefix=self._prefix + prefix)

    def line(self, text: str) -> None:
        """One progress line, flushed.

        Parameters
        ----------
        text : the line, without newline.
        """
        text = self._prefix + text
        if self._write is not None:
            self._write(text)
        else:
            print(text, file=self._stream, flush=True)

    @contextlib.contextmanager
    def counter(self, desc: str, total: float, *, unit: str, scale: float = 1.0) -> Iterator[Callable[[int], None]]:
        """A count toward ``total``: yields ``update(done)`` taking the number done so far.

        Parameters
        ----------
        desc : what is counted, e.g. ``"MOMS_nc24_collocated measured"``.
        total : the count at completion, in ``unit`` after ``scale``.
        unit : unit shown, e.g. ``"s simulated"``.
        scale : multiplies ``done`` into ``unit`` (e.g. the controller period, ticks -> s).
        """
        t0 = time.perf_counter()
        if self._bars:
            bar = tqdm(total=total, desc=self._prefix + desc, unit=unit, file=self._stream, dynamic_ncols=True, leave=True,
                       bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} {unit} [{elapsed}<{remaining}]")
            try:
                yield lambda done: bar.update(done * scale - bar.n)
            finally:
                bar.close()
            return
        last = [t0]
        state = {"done": 0.0}

        def update(done: int) -> None:
            state["done"] = done * scale
            now = time.perf_counter()
            if now - last[0] >= LINE_EVERY_S:
                last[0] = now
                self.line(self._status(desc, state["done"], total, unit, now - t0))

        try:
            yield update
        finally:
            if state["done"] > 0:
                self.line(self._status(desc, state["done"], total, unit, time.perf_counter() - t0))

    @staticmethod
    def _status(desc: str, done: float, total: float, unit: str, elapsed_s: float) -> str:
        rate = done / elapsed_s if elapsed_s > 0 else float("inf")
        eta = (total - done) / rate if rate > 0 else float("inf")
        return f"{desc}: {done:.1f}/{total:.1f} {unit} ({rate:.3g}/s, {elapsed_s:.0f} s elapsed, ETA {eta:.0f} s)"
