"""What every `topicfm-jax` command shares: the user-error type and the one way to report it."""

from __future__ import annotations

import sys

USER_ERROR = 2  # exit code of an error the user can fix (the message says how)


class UserError(Exception):
    """An error the user can fix; the message says how."""


def fail(msg: str, command: str | None = None, code: int = USER_ERROR) -> int:
    """Print "topicfm-jax[ <command>]: error: <msg>" to stderr and return the exit code `code`."""
    prog = "topicfm-jax" if command is None else f"topicfm-jax {command}"
    print(f"{prog}: error: {msg}", file=sys.stderr)
    return code


__all__ = ["USER_ERROR", "UserError", "fail"]
