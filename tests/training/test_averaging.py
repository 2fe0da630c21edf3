"""Weights after training: averaged checkpoints and pooled BatchNorm statistics (`pack --average --bn-pairs`)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax.checkpoint import TrainCheckpoints, load_model
from topicfm_jax.cli.main import main
from topicfm_jax.config import TrainConfig, preset
from topicfm_jax.inference.variables import _batch_statistics, pooled_batch_stats, prepare_variables
from topicfm_jax.training.averaging import AveragingError, average_variables, run_batches
from topicfm_jax.training.loop import build_data, run_record
from topicfm_jax.training.run_config import RunConfig
from topicfm_jax.training.step import create_state, variables_of

CFG = preset("small")
TC = TrainConfig(image_hw=(64, 96), batch_size=2, seed=3)
RUN = RunConfig(steps=10, preset="small", data="synthetic", epoch_length=10, val_pairs=2, workers=1)


def _images(seed, b=1):
    rng = np.random.default_rng(seed)
    return rng.random((b, 64, 96), np.float32), rng.random((b, 64, 96), np.float32)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.fixture(scope="module")
def state():
    """One train state of the small preset for the whole file (building it is most of each test's time)."""
    return create_state(CFG, TC)


def test_average_is_the_elementwise_mean_and_checks_shapes(state):
    v = variables_of(state)
    w = jax.tree.map(lambda x: x * 3.0 + 1.0, v)
    avg = average_variables([v, w])
    for a, x, y in zip(_leaves(avg), _leaves(v), _leaves(w), strict=True):
        assert a.dtype == np.float32
        np.testing.assert_allclose(a, (x.astype(np.float64) + y) / 2, rtol=1e-6, atol=1e-7)
    bad = jax.tree.map(lambda x: x, w)
    bad["params"]["backbone"]["conv1"]["kernel"] = np.zeros((1, 1, 1, 1), np.float32)
    with pytest.raises(AveragingError, match=r"conv1.*kernel.*\(1, 1, 1, 1\) in variables 1"):
        average_variables([v, bad])
    with pytest.raises(AveragingError, match="no variables"):
        average_variables([])


def test_pooled_stats_average_the_batches_statistics(state):
    """Two batches of one pair each: the first BatchNorm's mean is that of the four images together, its
    variance the mean of the two batches' variances (less than the four images', whose means differ);
    the result depends on neither the old statistics nor the batch order, and params stay."""
    v = prepare_variables(CFG, variables_of(state))
    (a0, a1), (b0, b1) = _images(0), _images(1)
    a0, a1 = a0 * 0.3, a1 * 0.3  # a dark batch and a bright one
    b0, b1 = 0.6 + 0.4 * b0, 0.6 + 0.4 * b1
    pooled = pooled_batch_stats(CFG, v, [(a0, a1), (b0, b1)])
    stats_of = _batch_statistics(CFG)

    def bn1(*pair):
        x0, x1 = (jnp.asarray(np.concatenate(ims)[..., None]) for ims in zip(*pair, strict=True))
        return stats_of(v["params"], v["batch_stats"], x0, x1)["backbone"]["bn1"]

    together, first, second = bn1((a0, a1), (b0, b1)), bn1((a0, a1)), bn1((b0, b1))
    got = pooled["batch_stats"]["backbone"]["bn1"]
    np.testing.assert_allclose(got["mean"], together["mean"], rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(got["var"], (np.asarray(first["var"]) + second["var"]) / 2, rtol=1e-5, atol=1e-7)
    assert np.all(np.asarray(got["var"]) < np.asarray(together["var"]))
    # deeper layers see batch-normalised inputs, so they differ; but they did change from the old statistics
    old = v["batch_stats"]["backbone"]["layer3_0"]["bn"]["mean"]
    assert np.abs(np.asarray(pooled["batch_stats"]["backbone"]["layer3_0"]["bn"]["mean"]) - old).max() > 1e-3
    garbage = dict(v, batch_stats=jax.tree.map(lambda x: x * 0 + 7.0, v["batch_stats"]))
    again = pooled_batch_stats(CFG, garbage, [(b0, b1), (a0, a1)])
    for x, y in zip(_leaves(pooled["batch_stats"]), _leaves(again["batch_stats"]), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    for x, y in zip(_leaves(pooled["params"]), _leaves(v["params"]), strict=True):
        np.testing.assert_array_equal(x, y)
    variances = [x for p, x in jax.tree_util.tree_flatten_with_path(pooled["batch_stats"])[0]
                 if jax.tree_util.keystr(p).endswith("['var']")]
    assert len(variances) > 10 and all(np.all(np.asarray(x) > 0) for x in variances)


def test_pooled_stats_refuse_bad_batches(state):
    v = variables_of(state)
    with pytest.raises(ValueError, match="no batches"):
        pooled_batch_stats(CFG, v, [])
    a0, a1 = _images(0, b=2)
    with pytest.raises(ValueError, match=r"batch 0 .*\(2, 64, 96\) and \(1, 64, 96\)"):
        pooled_batch_stats(CFG, v, [(a0, a1[:1])])


def test_run_batches_draw_training_pairs_only():
    meta = json.loads(json.dumps(run_record(CFG, TC, RUN, None)))  # as config.json holds it
    data = build_data(TC, RUN)
    train = {i: data.source[int(i)]["image0"] for i in data.train_idx}
    held = [data.source[int(i)]["image0"] for i in data.val_idx]
    batches = list(run_batches(meta, 5, seed=1))
    assert [b[0].shape for b in batches] == [(2, 64, 96), (2, 64, 96), (1, 64, 96)]
    seen = set()
    for im0, im1 in batches:
        assert im1.shape == im0.shape
        for x in im0:
            hits = [i for i, t in train.items() if np.array_equal(t, x)]
            assert len(hits) == 1 and not any(np.array_equal(h, x) for h in held)
            seen.add(hits[0])
    assert len(seen) == 5  # five different training pairs
    assert [b[0].tolist() for b in run_batches(meta, 5, seed=1)] == [b[0].tolist() for b in batches]
    assert [b[0].tolist() for b in run_batches(meta, 5, seed=2)] != [b[0].tolist() for b in batches]
    with pytest.raises(AveragingError, match=r"n_pairs must be in \[1, 8\]"):
        list(run_batches(meta, 9))
    with pytest.raises(AveragingError, match="no 'run' and 'train' keys"):
        list(run_batches({"model": CFG.to_dict()}, 2))


@pytest.fixture
def run_folder(state, tmp_path):
    """A train.py-like run folder with steps 1 and 2 (step 2: other weights) and its config.json."""
    ck = TrainCheckpoints(tmp_path / "run", keep=3)
    ck.write_config(run_record(CFG, TC, RUN, "python train.py --preset small"))
    ck.save(state.replace(step=jnp.asarray(1, jnp.int32)), {"loader": {}})
    other = state.replace(step=jnp.asarray(2, jnp.int32), params=jax.tree.map(lambda x: x + 0.5, state.params))
    ck.save(other, {"loader": {}})
    ck.close()
    return tmp_path / "run", variables_of(state), variables_of(other)


def test_pack_average_and_bn_pairs(run_folder, tmp_path, capsys):
    run, v1, v2 = run_folder
    out = tmp_path / "avg"
    assert main(["pack", str(run), str(out), "--average", "1,2", "--dtype", "float32"]) == 0, capsys.readouterr().err
    cfg, got = load_model(out)
    assert cfg == CFG
    want = average_variables([v1, v2])
    for a, b in zip(_leaves(got), _leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    meta = json.loads((out / "config.json").read_text())
    assert meta["packed_from"]["averaged_steps"] == [1, 2] and meta["packed_from"]["step"] is None
    assert meta["command"] == "python train.py --preset small"  # the run's record travels along

    out2 = tmp_path / "avg_bn"
    assert main(["pack", str(run), str(out2), "--average", "1,2", "--bn-pairs", "4", "--bn-seed", "5",
                 "--dtype", "float32", "--no-progress"]) == 0, capsys.readouterr().err
    _, got2 = load_model(out2)
    for a, b in zip(_leaves(got2["params"]), _leaves(want["params"]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    batches = list(run_batches(json.loads((run / "config.json").read_text()), 4, seed=5))
    expect = pooled_batch_stats(CFG, want, batches)["batch_stats"]
    for a, b in zip(_leaves(got2["batch_stats"]), _leaves(expect), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert json.loads((out2 / "config.json").read_text())["packed_from"]["bn_pairs"] == {"pairs": 4, "seed": 5}


def test_pack_average_errors(run_folder, tmp_path, capsys):
    run, _, _ = run_folder
    assert main(["pack", str(run), str(tmp_path / "a"), "--average", "1,2", "--step", "2"]) == 2
    assert "leave out --step and --latest" in capsys.readouterr().err
    assert main(["pack", str(run), str(tmp_path / "b"), "--average", "1,7"]) == 2
    assert "no step 7" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["pack", str(run), str(tmp_path / "c"), "--average", "2"])
    assert "two or more different steps" in capsys.readouterr().err
    model = tmp_path / "model"  # a model folder without the run's record: its pairs cannot be drawn
    assert main(["pack", str(run), str(model), "--step", "1"]) == 0
    meta = json.loads((model / "config.json").read_text())
    (model / "config.json").write_text(json.dumps({"model": meta["model"]}))
    assert main(["pack", str(model), str(tmp_path / "d"), "--bn-pairs", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--bn-pairs" in err and "no 'run' and 'train' keys" in err and str(model) in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "d").exists()
