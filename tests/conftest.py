"""Shared test fixtures. Tests that read ../shared fail (not skip) under CI=true when it is missing."""

import os
import tempfile
from pathlib import Path

# Test programs are small and most of the suite's time is XLA compiling them (on one core per worker), so:
# - one persistent compilation cache for the whole run: every xdist worker and every train.py / eval.py
#   subprocess a test starts (they inherit the environment) reuses what another has compiled.
#   JAX_COMPILATION_CACHE_DIR from the caller wins (an empty value turns the cache off);
# - XLA's backend (LLVM) optimisation level 0 and XLA:CPU's older (non-"fusion emitter") code generator:
#   the train step of the small preset at 64x96 compiles in 8-12 s instead of 22 s and runs 1.5x slower
#   (0.18 s instead of 0.12 s a step). Results agree with the defaults to float32 rounding (another
#   summation order), inside every test's tolerance. XLA_FLAGS from the caller are kept; when they
#   set the optimisation level themselves, nothing is added.
# Both are read when JAX starts its backend: set here, before any test imports JAX.
# - torch's OpenMP threads wait passively (as `evaluation.xfeat` sets when it is first to import torch): with
#   two xdist workers on two cores, spinning threads made XFeat's convolutions 20x slower. Read when torch loads.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(tempfile.gettempdir()) / "topicfm_jax_test_cache"))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")


def xla_flags(*flags: str) -> str:
    """XLA_FLAGS for a subprocess: this run's flags (with the test settings set below) plus `flags`."""
    return " ".join([os.environ.get("XLA_FLAGS", ""), *flags]).strip()


# The SfM refinement's featuremetric alignment (`sfm.refinement.featuremetric.align`: a 15-step loop of gathers and 2x2
# solves per point) is the exception: under those flags it runs 10-40x slower (0.7 s instead of 0.02 s for
# 1,024 points, 5 s instead of 0.4 s for 8,192) and compiles no faster, which made it most of the SfM tests'
# time. In this process it is the same function compiled with XLA's default level and emitters (jax.jit's
# compiler_options, for that computation alone). Subprocesses (CLI runs, documentation examples) keep the
# flags as they are.
XLA_DEFAULT_OPTIONS = {"xla_backend_optimization_level": 2, "xla_cpu_use_fusion_emitters": True}


def _align_with_xla_defaults() -> None:
    import jax

    from topicfm_jax.sfm.refinement import featuremetric

    featuremetric.align = jax.jit(featuremetric.align.__wrapped__, static_argnames=("iterations",),
                                  compiler_options=XLA_DEFAULT_OPTIONS)


if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = xla_flags(*TEST_XLA_FLAGS)
    _align_with_xla_defaults()  # before any test module imports `align`


import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def require_shared(*parts) -> Path:
    """SHARED / parts (or an absolute path under it); fails under CI=true when missing, else skips."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        msg = f"{p} is missing (the shared data folder beside the checkout)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return p


def require_module(name: str, in_ci: str, locally: str):
    """The module `name`; when it is missing, fails with `in_ci` under CI=true (CI installs it), else skips
    with `locally`."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{name} is not installed; {in_ci}")
        pytest.skip(f"{name} not installed ({locally})")


def require_pycolmap():
    return require_module("pycolmap", "CI installs it with .[dev] (the .[sfm] extra)", "pip install -e '.[sfm]'")


def require_torch():
    require_module("torch", "CI installs torch==2.13.0 with .[dev] (the .[baselines] extra)",
                   "pip install torch==2.13.0")


@pytest.fixture
def shared_parity():
    return require_shared("parity")


def assert_parity(rows, must_have) -> None:
    """Every `run_parity` row within tolerance, and every stage in `must_have` compared (the table on failure)."""
    from topicfm_jax.reference.parity import format_table

    table = format_table(rows)
    bad = [r for r in rows if not r.ok]
    assert not bad, "parity failures:\n" + table
    names = {r.quantity for r in rows}
    missing = set(must_have) - names
    assert not missing, f"stages not compared: {missing}\n{table}"


def textured_scene(h: int, w: int, seed: int):
    """Textured uint8 gray image: blurred noise at two scales plus a few filled shapes."""
    rng = np.random.default_rng(seed)
    a = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 3)
    a += cv2.resize(rng.uniform(0, 255, (h // 16 + 1, w // 16 + 1)).astype(np.float32), (w, h))
    for _ in range(12):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(a, c, int(rng.integers(4, 20)), float(rng.uniform(0, 500)), -1)
    a = (a - a.min()) / (a.max() - a.min()) * 255
    return a.astype(np.uint8)


def load_train_py():
    """train.py (the entry point at the checkout's root) as a module, loaded from its path (no sys.path edit)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "train.py"
    spec = importlib.util.spec_from_file_location("train_py_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
