"""Shared test fixtures. Tests that read ../shared fail (not skip) under CI=true when it is missing."""

import os
from pathlib import Path

import pytest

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


def require_torch():
    try:
        import torch  # noqa: F401
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("torch is not installed; .ci/run installs torch==2.13.0 for the converter tests")
        pytest.skip("torch not installed (pip install torch==2.13.0)")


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
