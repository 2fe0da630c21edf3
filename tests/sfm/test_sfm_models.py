"""A folder holding two places that no pair joins: `reconstruct` keeps every model the mapper makes, the largest
in OUT/model and the others in OUT/model_1, ... by size, and summary.json and the last line list them all."""

import contextlib
import io
import json
import shutil

import pytest
from conftest import require_pycolmap
from sfm_raw_matches import cli_settings, write_scene_matches
from sfm_scene import make_scene

from topicfm_jax.cli.main import main as cli
from topicfm_jax.sfm.mapping.colmap import read_model
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs, write_pairs


@pytest.mark.slow  # ~10 s: one reconstruction of two places
def test_two_places_give_two_models(tmp_path):
    require_pycolmap()
    a = make_scene(tmp_path / "a", n=4)
    b = make_scene(tmp_path / "b", n=3)
    images = a["images"]
    (images / "other").mkdir()
    for n in b["names"]:  # the second place in a subfolder of the first's images
        shutil.copy(b["images"] / n, images / "other" / n)
    b = {**b, "names": [f"other/{n}" for n in b["names"]]}
    pairs = exhaustive_pairs(a["names"]) + exhaustive_pairs(b["names"])  # nothing joins the two places
    write_pairs(tmp_path / "pairs.txt", pairs)
    out = tmp_path / "out"
    argv = ["reconstruct", str(images), str(out), "--pairs", str(tmp_path / "pairs.txt"), "--no-progress",
            "--camera-mode", "single", "--refine", "none"]
    settings = cli_settings(argv)
    write_scene_matches(a, out, settings, seed=1)
    write_scene_matches(b, out, settings, seed=2)  # the same store: every listed pair is matched already
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        assert cli(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    models = summary["models"]
    assert [m["path"] for m in models] == [str(out / "model"), str(out / "model_1")]
    assert [m["registered"] for m in models] == [4, 3] and summary["registered"] == 4
    assert set(models[0]["images"]) == set(a["names"]) and set(models[1]["images"]) == set(b["names"])
    assert {im.name for im in read_model(out / "model_1").images.values() if im.has_pose} == set(b["names"])
    line = stdout.getvalue().strip().splitlines()[-1]
    assert "1 more model(s)" in line and "model_1: 3 images" in line, line
    # a rerun clears the earlier models first: with only the first place's pairs, model_1 goes
    write_pairs(tmp_path / "pairs.txt", exhaustive_pairs(a["names"]))
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli(argv) == 0
    assert not (out / "model_1").exists() and len(json.loads((out / "summary.json").read_text())["models"]) == 1
