"""The package's messages go through stdlib `logging` (each module's `logging.getLogger(__name__)`, under the
"topicfm_jax" logger), so that an API user can silence or route them:

    logging.getLogger("topicfm_jax").setLevel(logging.ERROR)      # only errors
    logging.getLogger("topicfm_jax.sfm").addHandler(my_handler)   # SfM messages elsewhere

Without a handler, Python prints warnings and errors to stderr and drops the rest. The command-line entry points
(`topicfm-jax`, eval.py, train.py) call `log_to_console`: messages from INFO up on stderr, one line each, written
between the lines of the progress bars (`tqdm.write`) so that a bar is not torn.
"""

from __future__ import annotations

import logging
import sys

ROOT = "topicfm_jax"


class ConsoleHandler(logging.Handler):
    """Each record as its message alone on stderr, through `tqdm.write` (progress bars stay whole)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001 - logging must not raise
            self.handleError(record)


def log_to_console(level: int = logging.INFO) -> logging.Handler:
    """The package's messages from `level` up on stderr (once per process: a second call only sets the level)."""
    root = logging.getLogger(ROOT)
    handler = next((h for h in root.handlers if isinstance(h, ConsoleHandler)), None)
    if handler is None:
        handler = ConsoleHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(handler)
    root.setLevel(level)
    return handler


__all__ = ["ROOT", "ConsoleHandler", "log_to_console"]
