"""The package's messages go through stdlib `logging` (each module's `logging.getLogger(__name__)`, under the
"topicfm_jax" logger), so that an API user can silence or route them:

    logging.getLogger("topicfm_jax").setLevel(logging.ERROR)      # only errors
    logging.getLogger("topicfm_jax.sfm").addHandler(my_handler)   # SfM messages elsewhere

Without a handler, Python prints warnings and errors to stderr and drops the rest. The command-line entry points
(`topicfm-jax`, eval.py, train.py) run inside `terminal_messages`: the records from INFO up as plain lines,
written between the lines of the progress bars (`tqdm.write`) so that a bar is not torn, and only there (not
also through a root handler, such as the one Orbax's absl import sets up).
"""

from __future__ import annotations

import contextlib
import logging
import sys

ROOT = "topicfm_jax"


class TerminalHandler(logging.Handler):
    """Each record as its message alone: below WARNING on `info_stream` ("stdout" or "stderr"), WARNING and above
    on stderr, through `tqdm.write` (a progress bar is taken off the terminal for the line and put back). The
    streams are looked up at each record, so a replaced sys.stdout (pytest's) gets the lines."""

    def __init__(self, info_stream: str = "stdout"):
        super().__init__()
        self.info_stream = info_stream

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            info = sys.stdout if self.info_stream == "stdout" else sys.stderr
            stream = info if record.levelno < logging.WARNING else sys.stderr
            tqdm.write(self.format(record), file=stream)
            stream.flush()
        except Exception:  # noqa: BLE001 - logging's rule: a failing handler reports, never raises
            self.handleError(record)


@contextlib.contextmanager
def terminal_messages(name: str = ROOT, level: int = logging.INFO, info_stream: str = "stdout"):
    """While it runs, logger `name` shows its records from `level` up on the terminal (`TerminalHandler`), and
    only there. The logger's level, handlers and propagation are put back on exit."""
    logger = logging.getLogger(name)
    saved = logger.level, logger.propagate
    handler = TerminalHandler(info_stream)
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
    try:
        yield logger
    finally:
        logger.removeHandler(handler)
        logger.setLevel(saved[0])
        logger.propagate = saved[1]


__all__ = ["ROOT", "TerminalHandler", "terminal_messages"]
