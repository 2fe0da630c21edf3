"""tensorflow-datasets and array-record are the optional `tfds` extra: the package installs and imports
without them, `topicfm_jax.data.builders` names the extra when its builders are used without them,
and `.[dev]` (what CI installs) still brings them."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

WITHOUT_TFDS = """
import sys
sys.modules["tensorflow_datasets"] = None  # as if not installed: importing it raises ImportError
sys.modules["array_record"] = None
import topicfm_jax.data.builders as b
assert b.POSE_PAIR_FEATURES["K0"] == ((3, 3), b.np.float32)  # the plain part works
import topicfm_jax.inference.matcher, topicfm_jax.training.step  # nothing else needs it
import topicfm_jax.data.loader, topicfm_jax.cli.main
try:
    b.MegaDepthPairs
except ImportError as e:
    print("MESSAGE", e)
else:
    raise SystemExit("no ImportError")
"""


@pytest.mark.slow
def test_builders_without_tfds_name_the_extra():
    proc = subprocess.run([sys.executable, "-c", WITHOUT_TFDS], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    msg = proc.stdout.split("MESSAGE", 1)[1]
    assert "tensorflow-datasets and array-record" in msg and 'pip install "topicfm-jax[tfds]"' in msg, msg


def test_tfds_is_an_extra_that_dev_includes():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(project["dependencies"])
    assert "tensorflow-datasets" not in core and "array-record" not in core
    extras = project["optional-dependencies"]
    assert any(r.startswith("tensorflow-datasets") for r in extras["tfds"])
    assert any(r.startswith("array-record") for r in extras["tfds"])
    assert "topicfm-jax[tfds]" in extras["dev"]  # .ci/run installs .[dev]: the builder tests run in CI


RUN_BUILDER_TESTS = """
import sys
sys.modules["tensorflow_datasets"] = None
import pytest
sys.exit(pytest.main(["-q", "-p", "no:cacheprovider", "tests/data/test_builders.py"]))
"""


@pytest.mark.slow
def test_builder_tests_skip_without_tfds_but_fail_in_ci():
    import os

    env = {k: v for k, v in os.environ.items() if k != "CI"}
    local = subprocess.run([sys.executable, "-c", RUN_BUILDER_TESTS], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=300)
    assert local.returncode in (0, 5) and "1 skipped" in local.stdout, local.stdout[-2000:]  # 5: no test ran
    ci = subprocess.run([sys.executable, "-c", RUN_BUILDER_TESTS], cwd=ROOT, env={**env, "CI": "true"},
                        capture_output=True, text=True, timeout=300)
    assert ci.returncode != 0 and "CI installs them with .[dev]" in ci.stdout, ci.stdout[-2000:]


def test_sfm_is_an_extra_that_dev_includes():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "pycolmap" not in " ".join(project["dependencies"])
    extras = project["optional-dependencies"]
    assert any(r.startswith("pycolmap") for r in extras["sfm"])
    assert "topicfm-jax[sfm]" in extras["dev"]  # the SfM tests run in CI


WITHOUT_PYCOLMAP = """
import sys
sys.modules["pycolmap"] = None
import topicfm_jax.sfm.pipeline, topicfm_jax.sfm.localization.localize  # import fine
import topicfm_jax.evaluation.multiview
from topicfm_jax.sfm.errors import MissingExtraError, require_pycolmap
try:
    require_pycolmap()
except MissingExtraError as e:
    print("MESSAGE", e)
"""


def test_sfm_modules_import_without_pycolmap_and_name_the_extra():
    proc = subprocess.run([sys.executable, "-c", WITHOUT_PYCOLMAP], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "pip install 'topicfm-jax[sfm]'" in proc.stdout.split("MESSAGE", 1)[1]
