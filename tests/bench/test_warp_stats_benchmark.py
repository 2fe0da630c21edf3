"""studies/warp_stats.py: the zoom it reads off a pair is the warp's, its bins and loss shares add
up, and a low-overlap zoom carries less of the loss under 'match' than under 'pair'."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ws():
    return importlib.import_module("studies.warp_stats")


def test_bin_table_shares(ws):
    zooms = np.array([0.3, 1.0, 1.0, 2.5, 5.0])
    counts = np.array([100, 1000, 900, 0, 200])
    rows = {r["zoom"]: r for r in ws.bin_table(zooms, counts)}
    assert len(rows) == len(ws.ZOOM_EDGES) + 1
    assert sum(r["pairs"] for r in rows.values()) == 5
    assert rows["<0.35x"]["pairs"] == 1 and rows["0.9-1.1x"]["pairs"] == 2 and rows[">=2.8x"]["pairs"] == 1
    assert rows["0.9-1.1x"]["median_gt"] == 950
    assert rows["0.9-1.1x"]["match_weight_pct"] == pytest.approx(100 * 1900 / 2200)
    assert rows["0.9-1.1x"]["pair_weight_pct"] == pytest.approx(50.0)  # 2 of the 4 pairs with GT
    assert rows["2-2.8x"]["pair_weight_pct"] == 0.0  # a pair without GT carries no loss
    for key in ("pairs_pct", "match_weight_pct", "pair_weight_pct"):
        assert sum(r[key] for r in rows.values()) == pytest.approx(100.0)


def test_cli_reads_the_warp_zoom(ws, tmp_path, capsys):
    """Pure 2.2-2.6x zooms (no rotation, no mild pairs) all land in the 2-2.8x bin, with far fewer GT
    matches than identity-like pairs."""
    out = tmp_path / "w.json"
    args = ["--size", "128x160", "--warp-rotation", "0", "--warp-perspective", "0", "--warp-mild-fraction", "0",
            "--pairs", "4", "--json", str(out)]
    assert ws.main([*args, "--warp-scale", "2.2,2.6"]) == 0
    assert "loss share 'pair'" in capsys.readouterr().out
    rows = {r["zoom"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["2-2.8x"]["pairs"] == 4 and rows["2-2.8x"]["match_weight_pct"] == pytest.approx(100.0)
    zoomed = rows["2-2.8x"]["median_gt"]
    assert ws.main([*args, "--warp-scale", "0.95,1.05"]) == 0
    rows = {r["zoom"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["0.9-1.1x"]["pairs"] == 4
    assert 0 < zoomed < 0.4 * rows["0.9-1.1x"]["median_gt"]  # about 1 / 2.4^2 of the overlap


def test_weights_score_each_bin(ws, tmp_path, capsys):
    """--weights adds the held-out scores per bin (here a random `small` model on two zoom bins)."""
    from topicfm_jax.checkpoint import save_model
    from topicfm_jax.config import preset
    from topicfm_jax.models.topicfm import init_variables

    cfg = preset("small")
    save_model(tmp_path / "m", cfg, init_variables(cfg, image_hw=(64, 64)))
    out = tmp_path / "w.json"
    assert ws.main(["--size", "64x96", "--warp-scale", "0.9,2.2", "--warp-mild-fraction", "0", "--pairs", "3",
                    "--edges", "1.5", "--weights", str(tmp_path / "m"), "--json", str(out)]) == 0
    assert "correct matches %" in capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    assert [r["zoom"] for r in rows] == ["<1.5x", ">=1.5x"]
    for r in rows:
        if r["pairs"]:
            assert 0.0 <= r["precision_pct"] <= 100.0 and 0.0 <= r["auc5_pct"] <= 100.0
        else:
            assert "precision_pct" not in r
    with pytest.raises(SystemExit):
        ws.main(["--edges", "2,1"])
