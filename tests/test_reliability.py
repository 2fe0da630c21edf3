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
from topicfm_jax.cli.main import main
from topicfm_jax.config import preset
from topicfm_jax.inference.matcher import Matcher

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
    from topicfm_jax.reference.convert import to_reference_state_dict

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
    from topicfm_jax.inference import export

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


# -- item 3: Matcher input ranges ----------------------------------------------------------------

from topicfm_jax.config import ResizeConfig  # noqa: E402
from topicfm_jax.inference.matcher import MatchResult  # noqa: E402
from topicfm_jax.utils.images import INPUT_RANGES, InputError, InputWarning, to_gray_float  # noqa: E402


def _photo(h=96, w=128, seed=0):
    rng = np.random.default_rng(seed)
    import cv2

    a = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2)
    a = (a - a.min()) / (a.max() - a.min()) * 255
    return a.astype(np.uint8)


def test_uint16_holding_8_bit_data_warns():
    a = _photo()
    with pytest.warns(InputWarning, match=r"image0: uint16 image with values 0\.\.255: this looks like 8-bit data"):
        to_gray_float(a.astype(np.uint16), "image0")
    np.testing.assert_allclose(to_gray_float(a.astype(np.uint16) * 257), to_gray_float(a), atol=1e-6)  # full range


def test_wide_integers_outside_0_255_are_refused():
    a = _photo()
    with pytest.raises(InputError, match=r"image1: int64 image with values 0\.\.65535: .*uint16"):
        to_gray_float(a.astype(np.int64) * 257, "image1")
    with pytest.raises(InputError, match=r"int8 image with values -3\.\.-3"):
        to_gray_float(np.full((32, 32), -3, np.int8))
    np.testing.assert_array_equal(to_gray_float(a.astype(np.int32)), to_gray_float(a))  # 0..255: read as 8-bit


def test_floats_outside_0_1_or_0_255_are_refused():
    a = _photo()
    with pytest.raises(InputError, match=r"image0: float image with values -1\.\.1: .*\[0, 1\].*\(image \+ 1\) / 2"):
        to_gray_float(a / 127.5 - 1.0, "image0")
    with pytest.raises(InputError, match=r"values 0\.\.510"):
        to_gray_float(a * 2.0)
    np.testing.assert_allclose(to_gray_float(a / 255.0), to_gray_float(a), atol=1e-6)
    np.testing.assert_allclose(to_gray_float(a.astype(np.float32)), to_gray_float(a), atol=1e-6)  # [0, 255]
    assert to_gray_float(np.full((32, 32), 1.0005)).max() == 1.0  # within the tolerance, clipped


@pytest.mark.parametrize("shape", [(0, 0), (0, 0, 3), (240, 0, 3), (0, 320)])
def test_empty_arrays(shape):
    m = Matcher.random("small")
    with pytest.raises(InputError, match=r"image0: the image is empty"):
        m(np.zeros(shape, np.uint8), _photo())


def test_too_small_message_is_consistent():
    m = Matcher.random("small")
    with pytest.raises(InputError) as e:
        m.prepare(np.zeros((15, 15), np.uint8), "image0")
    msg = str(e.value)
    assert "15x15" in msg and "at least 16 px" in msg and "becomes" not in msg


def test_the_table_names_every_rule():
    assert set(INPUT_RANGES) == {"uint8", "uint16", "other integers", "floats", "refused"}


@pytest.mark.slow
def test_fuzz_matcher_inputs():
    """Random dtypes, shapes, value ranges, NaN/inf, empty arrays, numpy or jax: a result or InputError."""
    import jax.numpy as jnp

    m = Matcher.random("small", threshold=0.0, bucket=128).with_resize(ResizeConfig("longer", 128, False))
    rng = np.random.default_rng(16)
    dtypes = [np.uint8, np.uint16, np.int8, np.int16, np.int32, np.int64, np.uint32, np.float16, np.float32,
              np.float64, np.bool_, np.complex64]
    ranges = [(0, 1), (0, 255), (-1, 1), (0, 65535), (-1e6, 1e6), (0, 0), (250, 260)]
    outcomes = {"result": 0, "InputError": 0}
    base = _photo(160, 160, 1).astype(np.float64) / 255
    for case in range(40):
        sizes = [0, 1, 15, 16, 40, 80, 96, 130, 160]
        h, w = (int(x) for x in rng.choice(sizes, 2, p=[.05, .05, .05, .05, .05, .2, .2, .2, .15]))
        kind = rng.choice(7, p=[.4, .1, .25, .1, .05, .05, .05])
        shape = [(h, w), (h, w, 1), (h, w, 3), (h, w, 4), (h, w, 2), (h,), (1, h, w)][kind]
        dt = dtypes[rng.integers(len(dtypes))]
        lo, hi = ranges[rng.choice(len(ranges), p=[.3, .3, .1, .1, .1, .05, .05])]
        tex = np.resize(base, shape) if np.prod(shape) else np.zeros(shape)
        x = lo + (hi - lo) * tex
        if np.issubdtype(dt, np.floating) and x.size and rng.uniform() < 0.2:
            x.flat[rng.integers(x.size)] = rng.choice([np.nan, np.inf, -np.inf])
        with np.errstate(all="ignore"), _any_warnings():
            x = x.astype(dt)
        other = _photo(96, 128, case)
        if rng.uniform() < 0.3:
            x = jnp.asarray(x) if dt not in (np.int64, np.float64, np.uint32) else x
        pair = (x, other) if rng.uniform() < 0.5 else (other, x)
        try:
            with _any_warnings():
                r = m(*pair)
        except InputError as e:
            assert str(e) and "\n" not in str(e), f"case {case}: {e!r}"
            outcomes["InputError"] += 1
            continue
        assert isinstance(r, MatchResult), f"case {case}: {type(r)}"
        for kp in (r.keypoints0, r.keypoints1):
            assert np.isfinite(kp).all()
        outcomes["result"] += 1
    assert outcomes["result"] >= 5 and outcomes["InputError"] >= 5, outcomes


class _any_warnings:
    """Record (allow) warnings, e.g. InputWarning or numpy's cast warnings."""

    def __enter__(self):
        import warnings

        self._cm = warnings.catch_warnings(record=True)
        self._cm.__enter__()
        warnings.simplefilter("always")

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)


# -- item 7: damaged model folders, one line naming the file ---------------------------------------


def _one_line_error(capsys, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err and "Event loop is closed" not in err, err
    return err


@pytest.mark.parametrize("damage", ["not_json", "unknown_key", "not_a_dict", "npz_not_zip", "npz_truncated"])
def test_damaged_model_folder_api_and_cli(lite_copy, damage, capsys, tmp_path):
    cfg_file, npz = lite_copy / "config.json", lite_copy / "variables.npz"
    if damage == "not_json":
        cfg_file.write_text('{"model": {"backbone": ')
        bad, what = cfg_file, "not valid JSON"
    elif damage == "unknown_key":
        meta = json.loads(cfg_file.read_text())
        meta["model"]["foo"] = 1
        cfg_file.write_text(json.dumps(meta))
        bad, what = cfg_file, "unknown model config keys ['foo']"
    elif damage == "not_a_dict":
        cfg_file.write_text("[1, 2]")
        bad, what = cfg_file, "expected a JSON object"
    elif damage == "npz_not_zip":
        npz.write_text("hello")
        bad, what = npz, "not a readable weights archive"
    else:
        npz.write_bytes(npz.read_bytes()[:1000])
        bad, what = npz, "not a readable weights archive"
    with pytest.raises(CheckpointError) as e:
        Matcher.from_checkpoint(lite_copy)
    assert str(bad) in str(e.value) and what in str(e.value) and "\n" not in str(e.value)
    a = str(ROOT / "topicfm_jax" / "assets" / "san_marco_0.jpg")
    err = _one_line_error(capsys, ["match", a, a, "--weights", str(lite_copy), "--out", str(tmp_path / "o.png")])
    assert str(bad) in err and what in err
    err = _one_line_error(capsys, ["pack", str(lite_copy), str(tmp_path / "packed")])
    assert str(bad) in err and what in err
    assert not (tmp_path / "packed").exists()


def test_damaged_orbax_folder(tmp_path, small_vars, capsys):
    """An Orbax variables/ folder with truncated array files: one line, no 'Event loop is closed' noise."""
    d = save_model(tmp_path / "m", *small_vars)
    for f in (d / "variables").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[:50])
    with pytest.raises(CheckpointError, match=r"variables: cannot read the Orbax checkpoint"):
        load_model(d)
    err = _one_line_error(capsys, ["pack", str(d), str(tmp_path / "packed")])
    assert str(d / "variables") in err


def test_closed_loop_noise_is_dropped_only():
    import sys
    import types

    assert sys.unraisablehook is checkpoint._quiet_closed_loop or sys.unraisablehook.__name__ != "_quiet_closed_loop"
    seen = []
    prev = checkpoint._previous_unraisablehook
    checkpoint._previous_unraisablehook = seen.append
    try:
        checkpoint._quiet_closed_loop(types.SimpleNamespace(exc_value=RuntimeError("Event loop is closed")))
        other = types.SimpleNamespace(exc_value=RuntimeError("something else"))
        checkpoint._quiet_closed_loop(other)
    finally:
        checkpoint._previous_unraisablehook = prev
    assert seen == [other]


@pytest.mark.parametrize("content", [b"hello\n", b"PK\x03\x04 truncated zip", b"\x80\x04 broken pickle"])
@pytest.mark.parametrize("suffix", [".npz", ".pth", ".ckpt"])
def test_convert_unreadable_weights_file(tmp_path, capsys, content, suffix):
    if suffix != ".npz":
        pytest.importorskip("torch")
    f = tmp_path / f"w{suffix}"
    f.write_bytes(content)
    err = _one_line_error(capsys, ["convert", str(f), str(tmp_path / "out"), "--preset", "small"])
    assert str(f) in err and ("not a" in err or "not an" in err)
    assert not (tmp_path / "out").exists()


def test_convert_reference_config_not_json(tmp_path, capsys, small_vars):
    c = tmp_path / "ref.json"
    c.write_text("{oops")
    err = _one_line_error(capsys, ["convert", str(_small_npz(tmp_path, small_vars)), str(tmp_path / "out"),
                                   "--reference-config", str(c)])
    assert str(c) in err and "not valid JSON" in err


# -- item 8 (part): match CLI output checks before matching ----------------------------------------


def test_match_checks_outputs_before_matching(tmp_path, capsys, monkeypatch):
    from topicfm_jax.cli import match as match_cli

    a = str(ROOT / "topicfm_jax" / "assets" / "san_marco_0.jpg")
    ran = []
    monkeypatch.setattr(match_cli, "build_matcher", lambda args: ran.append(1) or (_ for _ in ()).throw(AssertionError))
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    err = _one_line_error(capsys, ["match", a, a, "--out", str(blocker / "o.png")])
    assert "--out" in err and "is not a folder" in err
    (tmp_path / "dir.png").mkdir()
    assert "is a folder" in _one_line_error(capsys, ["match", a, a, "--out", str(tmp_path / "dir.png")])
    err = _one_line_error(capsys, ["match", a, a, "--out", str(tmp_path / "o.png"), "--json", str(blocker / "m.json")])
    assert "--json" in err
    assert ran == []  # refused before the model was built or anything matched


@pytest.mark.slow
def test_match_json_suffix_any_case(tmp_path, capsys):
    a = str(ROOT / "topicfm_jax" / "assets" / "san_marco_0.jpg")
    rnd = ["--random-weights", "--preset", "small", "--threshold", "0", "--resize", "160", "--ransac", "none"]
    for name in ("a.JSON", "b.NPZ"):
        rc = main(["match", a, a, *rnd, "--out", str(tmp_path / "X.PNG"), "--json", str(tmp_path / name)])
        assert rc == 0, capsys.readouterr().err
    assert json.loads((tmp_path / "a.JSON").read_text())["num_matches"] >= 0
    assert "keypoints0" in np.load(tmp_path / "b.NPZ").files


def test_compiled_buckets_are_bounded():
    """The Matcher's per-bucket executables are an LRU of MAX_COMPILED_BUCKETS entries."""
    from topicfm_jax.inference import network

    assert isinstance(network._EXECUTABLES, network.BoundedCache)
    assert network._EXECUTABLES.limit == network.MAX_COMPILED_BUCKETS
    c = network.BoundedCache(2)
    c["a"], c["b"] = 1, 2
    assert c.get("a") == 1  # a is now the most recent
    c["c"] = 3
    assert list(c) == ["a", "c"] and c.get("b") is None


def test_match_help_names_the_images_and_presets():
    import subprocess
    import sys

    from topicfm_jax.config import PRESETS

    out = subprocess.run([sys.executable, "-m", "topicfm_jax.cli", "match", "--help"], capture_output=True,
                         text=True, timeout=60).stdout
    assert "first image" in out and "second image" in out
    assert all(name in out for name in PRESETS)
