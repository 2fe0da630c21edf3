"""The top-level API: `from topicfm_jax import Matcher, ...` gives the objects of their modules, lazily."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import topicfm_jax

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = ["Matcher", "MatchResult", "match", "preset", "ModelConfig", "from_reference_config",
            "load_reference_weights", "InputError", "InputWarning", "CheckpointError", "keep_freed_memory",
            "export_matcher", "load_exported"]


def test_every_public_name_is_its_modules_object():
    assert set(REQUIRED) <= set(topicfm_jax.__all__)
    assert sorted(topicfm_jax.__all__) == sorted(topicfm_jax._EXPORTS) and len(set(topicfm_jax.__all__)) == len(
        topicfm_jax.__all__)
    for name, module in topicfm_jax._EXPORTS.items():
        assert getattr(topicfm_jax, name) is getattr(importlib.import_module(module), name), name
    assert set(topicfm_jax.__all__) <= set(dir(topicfm_jax))
    from topicfm_jax import InputError, Matcher, from_reference_config, load_reference_weights, match, preset
    from topicfm_jax.inference.matcher import Matcher as M

    assert Matcher is M and callable(match) and callable(preset) and callable(from_reference_config)
    assert callable(load_reference_weights) and issubclass(InputError, ValueError)


def test_unknown_names_raise_attribute_error():
    with pytest.raises(AttributeError, match=r"module 'topicfm_jax' has no attribute 'Matchr'"):
        topicfm_jax.Matchr  # noqa: B018
    with pytest.raises(ImportError):
        from topicfm_jax import Matchr  # noqa: F401


LIGHT = """
import sys
import topicfm_jax
loaded = sorted(m for m in ("jax", "cv2", "flax", "torch", "orbax") if m in sys.modules)
assert loaded == [], f"import topicfm_jax loaded {loaded}"
from topicfm_jax import Matcher, match, preset, from_reference_config, load_reference_weights, InputError
assert "torch" not in sys.modules, "the public API imported torch"
from topicfm_jax import *  # noqa
assert Matcher.__module__ == "topicfm_jax.inference.matcher"
print("ok")
"""


def test_import_is_light_and_never_imports_torch():
    proc = subprocess.run([sys.executable, "-c", LIGHT], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]
