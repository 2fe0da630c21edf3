"""Reliability (issue 16): writers never leave a mixed folder, odd inputs get InputError, damaged model
folders get one line naming the file."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from topicfm_jax import checkpoint
from topicfm_jax.checkpoint import (
    CheckpointError,
    OutputExistsError,
    load_model,
    save_model,
    save_packed,
    shipped_weights_dir,
)
from topicfm_jax.cli import main
from topicfm_jax.config import preset
from topicfm_jax.matcher import Matcher

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small_vars():
    m = Matcher.random("small")
    return m.cfg, {k: {**m.variables[k]} for k in ("params", "batch_stats")}


@pytest.fixture
def lite_copy(tmp_path):
    d = tmp_path / "x"
    shutil.copytree(shipped_weights_dir(), d)
    return d


def _siblings(d: Path) -> list[str]:
    """Hidden entries beside `d`: temporary folders or files a writer left behind."""
    return sorted(p.name for p in d.parent.iterdir() if p.name.startswith("."))


def _small_npz(tmp_path, small_vars) -> Path:
    from topicfm_jax.convert import to_reference_state_dict

    f = tmp_path / "small_ref.npz"
    np.savez(f, **to_reference_state_dict(small_vars[1]))
    return f


# -- item 1: writers ---------------------------------------------------------------------------


def test_convert_refuses_a_non_empty_folder(lite_copy, tmp_path, small_vars, capsys):
    before = {p.name: p.read_bytes() for p in lite_copy.iterdir()}
    rc = main(["convert", str(_small_npz(tmp_path, small_vars)), str(lite_copy), "--preset", "small"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "is not empty" in err and "--force" in err and str(lite_copy) in err
    assert {p.name: p.read_bytes() for p in lite_copy.iterdir()} == before  # untouched
    cfg, _ = load_model(lite_copy)
    assert cfg == checkpoint.load_config(shipped_weights_dir())
    assert _siblings(lite_copy) == []


def test_convert_force_replaces_the_folder(lite_copy, tmp_path, small_vars, capsys):
    rc = main(["convert", str(_small_npz(tmp_path, small_vars)), str(lite_copy), "--preset", "small", "--force"])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in lite_copy.iterdir()) == ["config.json", "variables"]  # nothing old left
    cfg, v = load_model(lite_copy)
    assert cfg.backbone == preset("small").backbone
    np.testing.assert_array_equal(np.asarray(v["params"]["backbone"]["conv1"]["kernel"]),
                                  np.asarray(small_vars[1]["params"]["backbone"]["conv1"]["kernel"]))
    assert _siblings(lite_copy) == []


def test_an_empty_or_new_folder_is_written(tmp_path, small_vars):
    cfg, v = small_vars
    (tmp_path / "empty").mkdir()
    for d in (tmp_path / "empty", tmp_path / "new" / "deeper"):
        assert save_model(d, cfg, v) == d.resolve()
        assert load_model(d)[0] == cfg
    with pytest.raises(OutputExistsError, match="overwrite=True"):
        save_model(tmp_path / "empty", cfg, v)


def test_pack_refuses_then_forces(lite_copy, tmp_path, capsys):
    src = shipped_weights_dir()
    assert main(["pack", str(src), str(lite_copy), "--dtype", "float32"]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert np.load(lite_copy / "variables.npz")["params/backbone/conv1/kernel"].dtype == np.float16
    assert main(["pack", str(src), str(lite_copy), "--dtype", "float32", "--force"]) == 0
    assert np.load(lite_copy / "variables.npz")["params/backbone/conv1/kernel"].dtype == np.float32
    assert not (lite_copy / "README.md").exists()  # replaced, not merged
    load_model(lite_copy)
    assert _siblings(lite_copy) == []


@pytest.mark.parametrize("writer", ["save_model", "save_packed"])
def test_a_crash_mid_write_leaves_the_old_folder(lite_copy, small_vars, monkeypatch, writer):
    """The write fails after config.json is written (the arrays' writer raises): old folder intact, no temp."""
    cfg, v = small_vars
    before = {p.name: p.read_bytes() for p in lite_copy.iterdir()}

    def boom(*a, **k):
        raise OSError("disk full (simulated)")

    if writer == "save_model":
        monkeypatch.setattr(checkpoint.ocp.PyTreeCheckpointer, "save", boom)
    else:
        monkeypatch.setattr(checkpoint.np, "savez_compressed", boom)
    fn = getattr(checkpoint, writer)
    with pytest.raises(OSError, match="simulated"):
        fn(lite_copy, cfg, v, overwrite=True)
    assert {p.name: p.read_bytes() for p in lite_copy.iterdir()} == before
    assert load_model(lite_copy)[0] == checkpoint.load_config(shipped_weights_dir())
    assert _siblings(lite_copy) == []


def test_a_crash_during_the_swap_keeps_the_old_folder(lite_copy, small_vars, monkeypatch):
    """A failure of the final rename (old folder already moved aside) puts the old folder back."""
    cfg, v = small_vars
    real = checkpoint.os.rename
    calls = []

    def rename(a, b):
        calls.append((a, b))
        if len(calls) == 2:  # old -> aside worked; new -> place fails
            raise OSError("power cut (simulated)")
        return real(a, b)

    monkeypatch.setattr(checkpoint.os, "rename", rename)
    with pytest.raises(OSError, match="simulated"):
        save_packed(lite_copy, cfg, v, overwrite=True)
    monkeypatch.undo()
    assert len(calls) == 3  # aside, (failed) into place, back
    assert load_model(lite_copy)[0] == checkpoint.load_config(shipped_weights_dir())
    assert (lite_copy / "README.md").exists() and _siblings(lite_copy) == []


def test_save_exported_refuses_and_replaces_whole(tmp_path, monkeypatch):
    from topicfm_jax import export

    f = tmp_path / "m.jaxexp"
    export.save_exported(f, b"one")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        export.save_exported(f, b"two")
    def crash(*a):
        raise OSError("crash (simulated)")

    monkeypatch.setattr("os.replace", crash)
    with pytest.raises(OSError, match="simulated"):
        export.save_exported(f, b"two", overwrite=True)
    monkeypatch.undo()
    assert f.read_bytes() == b"one" and sorted(p.name for p in tmp_path.iterdir()) == ["m.jaxexp"]
    export.save_exported(f, b"two", overwrite=True)
    assert f.read_bytes() == b"two"


def test_loading_never_writes(tmp_path):
    """A config-only folder: CheckpointError, and no last/ created in it."""
    d = tmp_path / "cfg_only"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"model": preset("small").to_dict()}))
    with pytest.raises(CheckpointError, match="no weights"):
        Matcher.from_checkpoint(d)
    assert sorted(p.name for p in d.iterdir()) == ["config.json"]
