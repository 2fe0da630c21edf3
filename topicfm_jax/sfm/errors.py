"""The errors of the SfM and localization tools: each message says what to fix, in one line."""

from __future__ import annotations

SFM_EXTRA = "pip install 'topicfm-jax[sfm]'"


class SfmInputError(ValueError):
    """Bad input a user can fix (a missing image, a pairs file that does not parse, a model whose images
    are not in the image folder, ...); the message names the file and the fix."""


class MissingExtraError(ImportError):
    """An optional dependency of the SfM tools is not installed; the message names the extra."""


def require_pycolmap():
    """The pycolmap module, or MissingExtraError naming the `.[sfm]` extra."""
    try:
        import pycolmap
    except ImportError:
        raise MissingExtraError(f"pycolmap is not installed; the SfM and localization commands need it: "
                                f"{SFM_EXTRA}") from None
    return pycolmap


__all__ = ["SFM_EXTRA", "SfmInputError", "MissingExtraError", "require_pycolmap"]
