"""TopicFM feature matching in JAX.

    from topicfm_jax import Matcher
    result = Matcher.default()(image0, image1, ransac="F")

The public names below are loaded on first use (PEP 562), so `import topicfm_jax` stays light:
it imports neither JAX nor OpenCV until a name is used, and never torch (only
`load_reference_weights` on a .ckpt/.pth file does). Each name is the object of its module
(e.g. `topicfm_jax.Matcher is topicfm_jax.inference.matcher.Matcher`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from topicfm_jax.utils.lazy import lazy_exports

_EXPORTS = {  # public name -> the module it lives in
    "Matcher": "topicfm_jax.inference.matcher",
    "MatchResult": "topicfm_jax.inference.matcher",
    "match": "topicfm_jax.inference.network",
    "MatchOutput": "topicfm_jax.inference.network",
    "export_matcher": "topicfm_jax.inference.export",
    "load_exported": "topicfm_jax.inference.export",
    "preset": "topicfm_jax.config",
    "ModelConfig": "topicfm_jax.config",
    "ResizeConfig": "topicfm_jax.config",
    "from_reference_config": "topicfm_jax.config",
    "load_reference_weights": "topicfm_jax.reference.convert",
    "InputError": "topicfm_jax.utils.images",
    "InputWarning": "topicfm_jax.utils.images",
    "read_image": "topicfm_jax.utils.images",
    "CheckpointError": "topicfm_jax.checkpoint",
    "keep_freed_memory": "topicfm_jax.utils.host_memory",
}

__all__ = [  # the keys of _EXPORTS, spelled out for static tools
    "CheckpointError", "InputError", "InputWarning", "MatchOutput", "MatchResult", "Matcher", "ModelConfig",
    "ResizeConfig", "export_matcher", "from_reference_config", "keep_freed_memory", "load_exported",
    "load_reference_weights", "match", "preset", "read_image",
]

if TYPE_CHECKING:  # what static tools see; at run time `__getattr__` imports on first use
    from topicfm_jax.checkpoint import CheckpointError
    from topicfm_jax.config import ModelConfig, ResizeConfig, from_reference_config, preset
    from topicfm_jax.inference.export import export_matcher, load_exported
    from topicfm_jax.inference.matcher import Matcher, MatchResult
    from topicfm_jax.inference.network import MatchOutput, match
    from topicfm_jax.reference.convert import load_reference_weights
    from topicfm_jax.utils.host_memory import keep_freed_memory
    from topicfm_jax.utils.images import InputError, InputWarning, read_image


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
