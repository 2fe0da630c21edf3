"""Stopping a long SfM command cleanly: the first SIGINT (Ctrl-C) or SIGTERM asks the matching to stop
after the pairs in flight, so that every finished pair is in the raw-match store and a rerun continues;
a second signal stops at once (KeyboardInterrupt; the store is still closed on the way out).

`StopOnSignal` (a context manager; `match_pairs` runs inside one) installs the handlers in the main
thread; `match_pairs` looks at its `requested` between pair groups and raises `MatchingStopped`; the
command reports it in one line and exits 130, as train.py does. Outside the matching, Ctrl-C raises
KeyboardInterrupt at once (the files written so far are whole: `utils.whole_files`).
"""

from __future__ import annotations

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_CODE = 130  # 128 + SIGINT, the shell's code for a run stopped by Ctrl-C

class MatchingStopped(KeyboardInterrupt):
    """Matching stopped on a signal between pairs: `done` of `total` pairs in `store` (finished ones kept).

    A KeyboardInterrupt, so that code which handles Ctrl-C handles it, and uncaught it ends a program alike.
    """

    def __init__(self, signame: str, done: int, total: int, store):
        self.signame, self.done, self.total, self.store = signame, done, total, store
        super().__init__(f"stopped by {signame}: {done} of {total} pairs are matched and kept in {store}; run the "
                         "same command again to continue")


class StopOnSignal:
    """While inside: SIGINT/SIGTERM record a stop request (`requested`: the signal's name); a second raises
    KeyboardInterrupt. Outside the main thread it installs nothing (Python delivers signals there only)."""

    def __init__(self, what: str = "the pairs in flight"):
        self.what = what
        self.requested: str | None = None
        self._old: dict = {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name
        print(f"{self.requested}: stopping after {self.what} (send it again to stop at once)", file=sys.stderr,
              flush=True)

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


__all__ = ["SIGNALS", "EXIT_CODE", "MatchingStopped", "StopOnSignal"]
