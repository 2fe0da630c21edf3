"""`reconstruct` as a new user meets it: no model (what was written and why, summary.json strict JSON), a
JPEG cut short (skipped, named), Ctrl-C during the matching (one line, exit 130, a rerun continues), and a
run killed inside the merge or the database step (no half-written file taken for a finished one).

Most of it runs after the network: raw matches projected from the synthetic scene (`sfm_raw_matches.py`)
are put in OUT/raw_matches.h5 with the settings the command uses, so `reconstruct` finds every pair done.
"""

import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import require_pycolmap
from sfm_raw_matches import cli_settings, write_scene_matches
from sfm_scene import make_scene, reconstruct_argv
from sfm_stand_in import StandIn, Store

from topicfm_jax.cli.main import main as cli
from topicfm_jax.sfm.matching.pair_matching import match_pairs
from topicfm_jax.sfm.matching.store import MatchStore
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs
from topicfm_jax.utils.whole_files import partial_path, written_whole

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_pycolmap()
    return make_scene(tmp_path_factory.mktemp("scene"), n=4)


def strict_json(path: Path):
    def refuse(token):
        raise ValueError(f"{path} holds {token}, which is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_no_model_says_what_was_written_and_why(scene, tmp_path, capsys):
    """10 matches a pair: under COLMAP's 15 inliers, so no pair is verified and no model comes out."""
    out = tmp_path / "out"
    write_scene_matches(scene, out, cli_settings(reconstruct_argv(scene, out)), per_pair=10)
    (out / "model").mkdir()  # an older run's model: it must not survive beside this run's files
    assert cli(reconstruct_argv(scene, out)) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    line = lines[0]
    assert line.startswith("no model: 0/4 images registered: no pair passed COLMAP's two-view verification "
                           "(0 of 6 pairs with matches); 4 of 4 images without a verified pair: view_0.png, "), line
    assert line.endswith(f"-> {out}/raw_matches.h5, features.h5, matches.h5, database.db, summary.json"), line
    assert "model.png" not in line and not (out / "model.png").exists() and not (out / "model").exists()
    summary = strict_json(out / "summary.json")
    assert summary["mean_reprojection_error"] is None and summary["model"] is None
    assert summary["no_model"]["verified_pairs"] == 0 and summary["no_model"]["matched_pairs"] == 6
    assert summary["no_model"]["images_without_verified_pair"] == scene["names"]


@pytest.fixture(scope="module")
def finished_run(scene, tmp_path_factory):
    """A finished `reconstruct` of the scene's projected matches -> (OUT, exit status, stdout); tests that need
    such a run in their folder copy OUT."""
    out = tmp_path_factory.mktemp("finished") / "out"
    write_scene_matches(scene, out, cli_settings(reconstruct_argv(scene, out)))
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        code = cli(reconstruct_argv(scene, out))
    return out, code, stdout.getvalue()


def test_a_model_line_names_the_files_and_json_stays_strict(finished_run):
    out, code, stdout = finished_run
    assert code == 0
    line = stdout.strip()
    assert re.match(r"4/4 images registered, \d+ points, mean track length [\d.]+, reprojection error [\d.]+ px", line)
    assert line.endswith("features.h5, matches.h5, database.db, summary.json, model.png"), line
    summary = strict_json(out / "summary.json")
    assert summary["registered"] == 4 and summary["points3D"] > 100 and "no_model" not in summary
    assert not list(out.glob(".*.partial"))


def test_a_jpeg_cut_short_is_skipped_with_one_line_naming_it(tmp_path, caplog):
    import logging

    import cv2

    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(folder / f"im{k}.jpg"), rng.integers(0, 255, (48, 64), np.uint8))
    whole = (folder / "im0.jpg").read_bytes()
    (folder / "cut.jpg").write_bytes(whole[:len(whole) // 2])
    names = ["im0.jpg", "im1.jpg", "im2.jpg", "cut.jpg"]
    matcher, store = StandIn(), Store()
    with caplog.at_level(logging.INFO, logger="topicfm_jax"):
        stats = match_pairs(matcher, folder, exhaustive_pairs(names), store, progress=False)
    assert "cut.jpg" not in matcher.extracted and stats.pairs_matched == 3 and stats.pairs_skipped == 3
    assert list(stats.skipped_images) == ["cut.jpg"] and "incomplete JPEG" in stats.skipped_images["cut.jpg"]
    err = [r.getMessage() for r in caplog.records]  # the CLI prints these as lines (utils.log.terminal_messages)
    assert len(err) == 1 and err[0].startswith("skip image cut.jpg: cut.jpg: ") and str(folder / "cut.jpg") in err[0]


def test_library_messages_go_through_logging_and_can_be_silenced(tmp_path, capsys, caplog):
    import logging

    import cv2

    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "im0.jpg"), np.zeros((48, 64), np.uint8))
    (folder / "cut.jpg").write_bytes((folder / "im0.jpg").read_bytes()[:100])
    pairs = exhaustive_pairs(["im0.jpg", "cut.jpg"])
    with caplog.at_level(logging.WARNING, logger="topicfm_jax"):
        match_pairs(StandIn(), folder, pairs, Store(), progress=False)
    assert [(r.name, r.levelname) for r in caplog.records] == [("topicfm_jax.sfm.matching.pair_matching", "WARNING")]
    assert caplog.records[0].getMessage().startswith("skip image cut.jpg")
    capsys.readouterr()
    logging.getLogger("topicfm_jax").setLevel(logging.ERROR)  # an API user silences the package
    try:
        match_pairs(StandIn(), folder, pairs, Store(), progress=False)
    finally:
        logging.getLogger("topicfm_jax").setLevel(logging.NOTSET)
    assert capsys.readouterr().err == ""


def test_written_whole_keeps_the_old_file_on_an_error(tmp_path):
    target = tmp_path / "features.h5"
    target.write_text("old")
    with pytest.raises(RuntimeError), written_whole(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert target.read_text() == "old" and not partial_path(target).exists()
    with written_whole(target) as tmp:
        assert tmp.parent == target.parent and tmp.name == ".features.h5.partial"
        tmp.write_text("new")
    assert target.read_text() == "new"
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "old.bin").write_text("x")
    with written_whole(tmp_path / "model", folder=True) as tmp:
        (tmp / "cameras.bin").write_text("y")
    assert [p.name for p in (tmp_path / "model").iterdir()] == ["cameras.bin"]


# ----------------------------------------------------------------------------- killed runs (subprocesses)

KILLER = """
import os, signal, sys
import h5py

stage = sys.argv[1]
if stage == "database":  # images, keypoints and matches are in; the verification never finishes
    import topicfm_jax.sfm.mapping.colmap as colmap

    colmap.verify_matches = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
else:  # a kill after the third dataset of features.h5 or matches.h5, however it is written
    real, seen = h5py.Group.create_dataset, [0]

    def create_dataset(self, *a, **k):
        if os.path.basename(self.file.filename) in (stage + ".h5", "." + stage + ".h5.partial"):
            seen[0] += 1
            if seen[0] == 3:
                os.kill(os.getpid(), signal.SIGKILL)
        return real(self, *a, **k)

    h5py.Group.create_dataset = create_dataset
from topicfm_jax.cli.main import main

sys.exit(main(sys.argv[2:]))
"""


def subprocess_env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["features", "matches", "database"])
def test_a_run_killed_in_a_stage_leaves_no_half_file_and_the_rerun_redoes_it(scene, finished_run, tmp_path, stage,
                                                                             capsys):
    import h5py
    import pycolmap

    out = tmp_path / "out"
    assert finished_run[1] == 0
    shutil.copytree(finished_run[0], out)  # a finished run first: its files must not mix with the killed run's
    killed = subprocess.run([sys.executable, "-c", KILLER, stage, *reconstruct_argv(scene, out)], env=subprocess_env(),
                            capture_output=True, text=True, timeout=300)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    # nothing half-written under a final name; nothing left of the older run downstream of the raw matches
    # (the default refinement, rba, streams: features.h5 and matches.h5 are written side by side as the merge gives
    # them, so a kill in either leaves neither under its final name)
    after = {"features": [], "matches": [], "database": ["features.h5", "matches.h5"]}[stage]
    present = sorted(n for n in ("features.h5", "matches.h5", "database.db", "model", "summary.json", "model.png")
                     if (out / n).exists())
    assert present == after, present
    for name in after:  # those that are there are whole: they open and hold every image / pair
        with h5py.File(out / name, "r") as f:
            assert (len(f) if name == "features.h5" else sum(len(g) for g in f.values())) == {"features.h5": 4,
                                                                                             "matches.h5": 6}[name]
    assert partial_path(out / ("database.db" if stage == "database" else f"{stage}.h5")).exists()
    # the rerun makes every stage again, whole, and the leftovers go
    assert cli(reconstruct_argv(scene, out)) == 0
    assert capsys.readouterr().out.startswith("4/4 images registered")
    assert not list(out.glob(".*.partial"))
    with pycolmap.Database.open(out / "database.db") as db:
        assert db.num_images() == 4 and db.num_verified_image_pairs() == 6
    with h5py.File(out / "matches.h5", "r") as f:
        assert sum(len(g) for g in f.values()) == 6
    assert strict_json(out / "summary.json")["registered"] == 4


# ----------------------------------------------------------------------------- Ctrl-C during the matching


def start_watching(proc, seen: list[str], pattern: re.Pattern, reached: threading.Event):
    """Read the process's stderr in a thread (into `seen`), setting `reached` once `pattern` matches it."""

    def read():
        buf = ""
        for ch in iter(lambda: proc.stderr.read(1), ""):
            buf += ch
            if pattern.search(buf):
                reached.set()
        seen.append(buf)

    t = threading.Thread(target=read, daemon=True)
    t.start()
    return t


@pytest.mark.slow
def test_ctrl_c_during_matching_stops_with_one_line_and_the_rerun_continues(scene, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "topicfm_jax.cli", *reconstruct_argv(scene, out, "--resize", "192")[:3],
           "--camera-mode", "single", "--resize", "192"]  # with progress bars: they say how far it is
    proc = subprocess.Popen(cmd, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen, reached = [], threading.Event()
    reader = start_watching(proc, seen, re.compile(r"matching:.*\b2/6\b"), reached)
    try:
        assert reached.wait(300), "the matching did not reach 2 of 6 pairs"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(10)
    err = seen[0]
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and time.monotonic() - t0 < 60
    last = [line for line in re.split(r"[\r\n]", err) if line.strip()][-1]
    m = re.fullmatch(rf"topicfm-jax reconstruct: stopped by SIGINT: (\d) of 6 pairs are matched and kept in "
                     rf"{re.escape(str(out))}/raw_matches.h5; run the same command again to continue", last)
    assert m, last
    done = int(m.group(1))
    assert 2 <= done < 6
    assert "SIGINT: stopping after the pairs in flight" in err
    with MatchStore(out / "raw_matches.h5", {}, mode="r") as store:  # closed cleanly, every finished pair in it
        assert len(store.pairs()) == done
    assert not (out / "features.h5").exists()
    rerun = subprocess.run(cmd + ["--no-progress"], env=subprocess_env(), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    summary = strict_json(out / "summary.json")
    assert summary["matching"]["pairs_done_before"] == done and summary["matching"]["pairs_matched"] == 6 - done
    assert summary["registered"] == 4
