"""The evaluation (evaluation.runner.main, what eval.py runs) with bad inputs and interrupted runs:
problems reported at once, bad pairs skipped with a reason, results.json kept as pairs finish, and a
re-run continues."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from topicfm_jax.data.manifest import read_manifest, validate_pairs
from topicfm_jax.evaluation import runner

ROOT = Path(__file__).resolve().parents[2]
CONVENTIONS = {k: "relative to the folder holding this manifest" for k in
               ("paths", "size", "pixel_coords", "homography", "pose", "correspondences")}


H_OK = [[1.0, 0.02, 3.0], [-0.01, 1.0, 2.0], [0.0, 0.0, 1.0]]
K_OK = [[100.0, 0, 48], [0, 100.0, 40], [0, 0, 1]]
T_OK = [[1.0, 0, 0, 0.3], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


def _write_manifest(root: Path, entries: list[dict]) -> Path:
    for w, h, name in ((96, 80, "a"), (96, 80, "b"), (112, 80, "wide")):
        img = np.random.default_rng(len(name)).integers(0, 255, (h, w, 3), dtype=np.uint8)
        cv2.imwrite(str(root / f"{name}.png"), img)
    (root / "text.png").write_text("not an image\n")
    path = root / "manifest.json"
    path.write_text(json.dumps({"conventions": CONVENTIONS, "pairs": entries}))
    return path


def _h(pid, **kw):
    e = {"id": pid, "dataset": "syn", "kind": "homography", "category": "c", "image0": "a.png",
         "image1": "b.png", "size0": [96, 80], "size1": [96, 80], "H_0to1": H_OK}
    return {**e, **kw}


def _pose(pid, **kw):
    e = {"id": pid, "dataset": "syn", "kind": "pose", "category": "p", "image0": "a.png",
         "image1": "b.png", "size0": [96, 80], "size1": [96, 80], "K0": K_OK, "K1": K_OK, "T_0to1": T_OK}
    return {**e, **kw}


BAD = {
    "zero-H": _h("zero-H", H_0to1=np.zeros((3, 3)).tolist()),
    "rank1-H": _h("rank1-H", H_0to1=np.outer([1.0, 2.0, 1.0], [0.5, 1.0, 1.0]).tolist()),
    "missing": _h("missing", image1="nowhere.png"),
    "text": _h("text", image0="text.png"),
    "size": _h("size", size1=[100, 80]),
    "badK": _pose("badK", K1=[[-100.0, 0, 48], [0, 100.0, 40], [0, 0, 1]]),
    "badT": _pose("badT", T_0to1=[[2.0, 0, 0, 0.3], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
    "shapeH": _h("shapeH", H_0to1=[[1, 0], [0, 1]]),
}
EXPECT = {"zero-H": "all zeros", "rank1-H": "singular", "missing": "nowhere.png", "text": "cannot decode",
          "size": "declared 100x80", "badK": "focal", "badT": "not a rotation", "shapeH": "shape"}


class Counting:
    """A cheap fake method: shifted grid matches; records the image sizes it saw; can fail on cue."""

    def __init__(self, fail_on_call=None, exc=KeyboardInterrupt):
        self.calls, self.fail_on_call, self.exc = 0, fail_on_call, exc

    def __call__(self, image0, image1):
        self.calls += 1
        if self.calls == self.fail_on_call:
            raise self.exc("stopped here")
        if image0.shape[1] == 112:
            raise ValueError("cannot match the wide image")
        gx, gy = np.meshgrid(np.linspace(5, image0.shape[1] - 10, 6), np.linspace(5, image0.shape[0] - 10, 5))
        k0 = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float32)
        return {"keypoints0": k0, "keypoints1": k0 + np.float32([2.0, 1.0]),
                "confidence": np.linspace(1, 0.5, len(k0)).astype(np.float32)}


def _argv(manifest, out, *extra):
    return ["--methods", "", "--manifest", str(manifest), "--out", str(out), "--no-progress",
            "--n-examples", "0", *extra]


def test_validate_pairs_finds_every_problem(tmp_path):
    manifest = _write_manifest(tmp_path, [_h("good"), _pose("goodpose"), *BAD.values()])
    pairs, problems = read_manifest(manifest, check_exists=False)
    assert [p.id for p in problems] == ["shapeH"] and "'H_0to1' has shape (2, 2)" in problems[0].message
    found = validate_pairs(pairs)
    assert set(found) == set(BAD) - {"shapeH"}
    for pid, msgs in found.items():
        assert any(EXPECT[pid] in m for m in msgs), (pid, msgs)


def test_eval_reports_all_problems_and_skips_bad_pairs(tmp_path, capsys):
    manifest = _write_manifest(tmp_path, [_h("good"), *BAD.values(), _pose("goodpose"),
                                          _h("wide", image0="wide.png", size0=[112, 80])])
    doc = runner.main(_argv(manifest, tmp_path / "o"), extra_methods={"m": Counting()})
    err = capsys.readouterr().err
    assert f"{len(BAD)} input problem(s)" in err
    for pid, text in EXPECT.items():
        assert any(line.startswith(f"  skip {pid}:") and text in line for line in err.splitlines()), pid
    assert "skip wide: ValueError: cannot match the wide image" in err  # run-time failure, one line
    saved = json.loads((tmp_path / "o" / "results.json").read_text())
    assert saved["meta"]["complete"] is True
    assert {r["id"] for r in saved["pairs"]} == {"good", "goodpose"}
    skipped = {s["id"]: s for s in saved["skipped"]}
    assert set(skipped) == set(BAD) | {"wide"}
    assert skipped["wide"]["stage"] == "run" and "cannot match" in skipped["wide"]["reason"]
    for pid, text in EXPECT.items():
        assert skipped[pid]["stage"] == "input" and text in skipped[pid]["reason"], pid
    assert doc["summary"]["homography/syn/c"]["m"]["pairs"] == 1


def test_eval_strict_and_nothing_left_exit_2(tmp_path, capsys):
    manifest = _write_manifest(tmp_path, [_h("good"), BAD["zero-H"]])
    with pytest.raises(SystemExit) as e:
        runner.main(_argv(manifest, tmp_path / "o", "--strict"), extra_methods={"m": Counting()})
    assert e.value.code == 2 and "refusing (--strict)" in capsys.readouterr().err
    manifest = _write_manifest(tmp_path, [BAD["zero-H"], BAD["text"]])
    with pytest.raises(SystemExit) as e:
        runner.main(_argv(manifest, tmp_path / "o"), extra_methods={"m": Counting()})
    assert e.value.code == 2 and "no valid pair left" in capsys.readouterr().err


def test_eval_interrupted_run_keeps_results_and_continues(tmp_path, capsys):
    manifest = _write_manifest(tmp_path, [_h("p1"), _h("p2", H_0to1=np.eye(3).tolist()), _pose("p3")])
    out = tmp_path / "o"
    with pytest.raises(KeyboardInterrupt):
        runner.main(_argv(manifest, out), extra_methods={"m": Counting(fail_on_call=2)})
    saved = json.loads((out / "results.json").read_text())
    assert saved["meta"]["complete"] is False
    assert [r["id"] for r in saved["pairs"]] == ["p1"]
    assert not list(out.glob("*.tmp"))
    first = saved["pairs"][0]
    # the re-run computes only p2 and p3 and keeps p1 as it was
    again = Counting()
    doc = runner.main(_argv(manifest, out), extra_methods={"m": again})
    assert again.calls == 2 and "1 of 3 pairs already done" in capsys.readouterr().err
    saved = json.loads((out / "results.json").read_text())
    assert saved["meta"]["complete"] is True
    assert [r["id"] for r in saved["pairs"]] == ["p1", "p2", "p3"]
    assert saved["pairs"][0] == first
    assert doc["summary"]["homography/syn/c"]["m"]["pairs"] == 2
    # other settings are refused; --restart recomputes everything
    with pytest.raises(SystemExit) as e:
        runner.main(_argv(manifest, out, "--seed", "1"), extra_methods={"m": Counting()})
    assert e.value.code == 2 and "seed" in capsys.readouterr().err
    fresh = Counting()
    runner.main(_argv(manifest, out, "--restart"), extra_methods={"m": fresh})
    assert fresh.calls == 3
