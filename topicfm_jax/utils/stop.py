"""Stopping a long run cleanly on a signal: the first SIGINT (Ctrl-C) or SIGTERM only records a request, which
the run looks at between units of work (training steps, groups of pairs); a second raises KeyboardInterrupt,
which stops at once.

`StopOnSignal` is the one handler pair of the package: `train.py`'s loop (`training.stop.StopRequest`) and the
SfM matching (`sfm.matching.pair_matching`) both stop through it, and both exit with `EXIT_CODE`.
"""

from __future__ import annotations

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_CODE = 130  # 128 + SIGINT, the shell's code for a run stopped by Ctrl-C


class StopOnSignal:
    """SIGINT/SIGTERM handlers that record a stop request (`requested`: the signal's name, None before one); a
    second signal raises KeyboardInterrupt. `what` says in the one line printed what the run finishes first.

    A context manager (handlers installed on entry, the old ones back on exit), or `install()` / `restore()`
    by hand. Outside the main thread nothing is installed (Python delivers signals to the main thread only)."""

    def __init__(self, what: str = "the work in flight"):
        self.what = what
        self.requested: str | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name
        print(f"{self.requested}: stopping after {self.what} (send it again to stop at once)", file=sys.stderr,
              flush=True)

    def install(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __enter__(self) -> StopOnSignal:
        return self.install()

    def __exit__(self, *exc) -> None:
        self.restore()


__all__ = ["SIGNALS", "EXIT_CODE", "StopOnSignal"]
