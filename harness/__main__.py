"""``python -m harness`` and the ``harness`` command.

A signal that arrives while the command is still importing its modules (seconds: MuJoCo,
SciPy, Rerun) ends it at once with exit 130 and one line: nothing has been written yet.
``harness.cli.main`` then installs the real handlers (``harness.cancel.signals_cancel``).

An interrupted command (exit 130) has closed its files whole by the time ``harness.cli.main``
returns; it then runs the exit handlers (``atexit``: e.g. ending the worker processes of an
abandoned Dask cluster) and ends without the interpreter's teardown of every module and
object, which takes ~1.5 s here after the imports of this package and would push the exit
past a second.
"""

import atexit
import os
import signal
import sys

#: Exit status of an interrupted command (``harness.cli.EXIT_INTERRUPTED``; not imported: that is the slow part).
EXIT_INTERRUPTED = 130


def _early_exit(signum: int, frame: object) -> None:
    os.write(2, b"harness: interrupted while starting; nothing was written\n")
    os._exit(EXIT_INTERRUPTED)


def main() -> int:
    """Install the start-up signal handlers, then import and run ``harness.cli.main``."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) not in (signal.SIG_IGN, None):
            signal.signal(sig, _early_exit)
    from harness.cli import main as cli_main  # lazy: the handlers above must be in place before the slow imports

    code = cli_main()
    if code == EXIT_INTERRUPTED:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        atexit._run_exitfuncs()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
