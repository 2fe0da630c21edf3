"""TopicFM+ training: the detector temperature schedule and how it reaches the model, the pairs' geometry
for the 'sym_epi' fine loss, train steps on homography and depth + pose pairs, overfitting two pairs with
a small TopicFM-fast, and `train.py --preset fast`."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax import geometry
from topicfm_jax.config import ConfigError, LossConfig, TrainConfig, preset
from topicfm_jax.data.sources import make_source
from topicfm_jax.models.fine import MixerFineNet, _grid, dynamic_fine_matching
from topicfm_jax.models.topicfm import init_variables
from topicfm_jax.parallel import make_mesh, replicate, shard_batch
from topicfm_jax.training.step import (
    create_state,
    detector_temperature,
    jit_train_step,
    loss_and_aux,
    pair_geometry,
    temperature_scheduled,
    with_detector_temperature,
)
from topicfm_jax.training.validation import held_out_scores

ROOT = Path(__file__).resolve().parents[2]


def small_fast():
    """TopicFM-fast's algorithm (full attention, 2 heads, no topic sampling: the features cross-attend to
    the seeds) at the `plus_small` dims."""
    base = preset("plus_small")
    return base.replace(coarse=dataclasses.replace(base.coarse, attention="full", nhead=2, n_samples=0,
                                                   n_topic_transformers=1))


def with_loss(cfg, **kw):
    return cfg.replace(loss=dataclasses.replace(cfg.loss, **kw))


# ---------------------------------------------------------------------------------------------------
# detector temperature


def test_temperature_schedule_values():
    lin = LossConfig(detector_temperature_start=1.0, detector_temperature_steps=10, detector_temperature_decay="linear")
    exp = dataclasses.replace(lin, detector_temperature_decay="exponential")
    assert temperature_scheduled(lin) and not temperature_scheduled(LossConfig())
    for step, want_lin, want_exp in ((0, 1.0, 1.0), (5, 0.55, 0.1**0.5), (2, 0.82, 0.1**0.2)):
        assert float(detector_temperature(lin, step)) == pytest.approx(want_lin, rel=1e-6)
        assert float(detector_temperature(exp, step)) == pytest.approx(want_exp, rel=1e-6)
    for step in (10, 11, 10**6):  # exactly the test-time value from the last step of the schedule on
        assert float(detector_temperature(lin, step)) == float(detector_temperature(exp, step)) == np.float32(0.1)
    # traced steps (the train step's int32 counter), no Python control flow on them
    steps = jnp.arange(12, dtype=jnp.int32)
    got = np.asarray(jax.jit(jax.vmap(lambda s: detector_temperature(exp, s)))(steps))
    want = np.where(np.arange(12) >= 10, 0.1, 0.1 ** np.minimum(np.arange(12) / 10, 1.0))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # the default: 0.1 throughout, also with steps given but start at 0.1
    assert float(detector_temperature(LossConfig(), 123)) == np.float32(0.1)
    assert not temperature_scheduled(LossConfig(detector_temperature_steps=100))


@pytest.mark.parametrize("kw,message", [
    ({"detector_temperature_start": 0.0}, "detector_temperature_start"),
    ({"detector_temperature_steps": -1}, "detector_temperature_steps"),
    ({"detector_temperature_decay": "cosine"}, "detector_temperature_decay"),
    ({"sym_epi_clamp_px": 0.0}, "sym_epi_clamp_px"),
    ({"fine_type": "l2"}, "fine_type"),
])
def test_loss_config_checks(kw, message):
    with pytest.raises(ConfigError, match=message):
        LossConfig(**kw)


def _softmax(x, axis=-1):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def test_detector_temperature_through_the_output_layer_is_the_tempered_softmax():
    """`with_detector_temperature(params, T)` run at the model's fixed 0.1 is the fine matching at T:
    checked against the dynamic fine matching in float64 numpy on the unscaled detector scores."""
    cfg = preset("plus_small")
    net = MixerFineNet(cfg.fine.window, cfg.fine.d_model, cfg.fine.n_mixer_blocks)
    rng = np.random.default_rng(0)
    w0, w1 = (jnp.asarray(rng.normal(size=(6, 25, cfg.fine.d_model)).astype(np.float32)) for _ in range(2))
    params = {"fine_net": jax.device_get(net.init(jax.random.PRNGKey(3), w0, w1)["params"])}

    @jax.jit
    def tempered(T):  # the temperature as a traced value, as in the train step
        scaled = with_detector_temperature(params, T)
        q0, q1, score = net.apply({"params": scaled["fine_net"]}, w0, w1)
        return q0, q1, score, dynamic_fine_matching(q0, q1, score)

    assert jax.tree.structure(with_detector_temperature(params, 0.5)) == jax.tree.structure(params)
    # at 0.1 the scale is exactly 1: the network's own outputs (and detector scores)
    o0, o1, raw = (np.asarray(x, np.float64) for x in tempered(jnp.float32(0.1))[:3])
    grid = _grid(cfg.fine.window).astype(np.float64)
    for T in (1.0, 0.35, 0.1):
        q0, _, score, fm = tempered(jnp.float32(T))
        np.testing.assert_array_equal(np.asarray(q0), o0.astype(np.float32))  # the windows are untouched
        np.testing.assert_allclose(np.asarray(score), raw * 0.1 / T, rtol=1e-5, atol=1e-6)
        heat0 = _softmax(raw / T)
        f0 = np.einsum("nr,nrc->nc", heat0, o0)
        heat1 = _softmax(np.einsum("nc,nrc->nr", f0, o1) / np.sqrt(o0.shape[-1]))
        np.testing.assert_allclose(np.asarray(fm["coords0"]), heat0 @ grid, atol=2e-5)
        np.testing.assert_allclose(np.asarray(fm["coords1"]), heat1 @ grid, atol=2e-5)
        np.testing.assert_allclose(np.asarray(fm["fine_conf"]), heat1.max(-1), rtol=1e-4)
    with pytest.raises(KeyError, match="detector_1"):
        with_detector_temperature({"fine_net": {}}, jnp.float32(0.5))


# ---------------------------------------------------------------------------------------------------
# the pairs' geometry


def _rotation(axis, deg):
    """Rodrigues' formula, float64."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.deg2rad(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def test_pair_geometry_of_depth_pose_and_homography_batches():
    K0 = np.array([[[300.0, 0, 160], [0, 310, 120], [0, 0, 1]]] * 2, np.float32)
    K1 = np.array([[[280.0, 0, 150], [0, 290, 125], [0, 0, 1]]] * 2, np.float32)
    T = np.stack([np.eye(4)] * 2).astype(np.float32)
    T[0, :3, :3], T[0, :3, 3] = _rotation([0.2, 1, 0], 8), [-0.6, 0.05, 0.1]
    T[1, :3, :3], T[1, :3, 3] = _rotation([1, 0, 0.3], -5), [0.1, 0.4, -0.2]
    F = np.asarray(pair_geometry({"K0": K0, "K1": K1, "T_0to1": T, "depth0": np.zeros((2, 8, 8))})["F_0to1"])
    for b in range(2):
        want = geometry.fundamental_from_pose(T[b], K0[b], K1[b])
        want = want / np.linalg.norm(want)
        got = F[b] / np.linalg.norm(F[b])
        sign = np.sign(np.sum(got * want))
        np.testing.assert_allclose(sign * got, want, atol=2e-6)
    H = np.stack([np.eye(3)] * 2).astype(np.float32)
    got = pair_geometry({"H_0to1": H, "K0": K0, "K1": K1, "T_0to1": T})
    assert list(got) == ["H_0to1"]
    np.testing.assert_array_equal(np.asarray(got["H_0to1"]), H)
    with pytest.raises(KeyError, match="T_0to1"):
        pair_geometry({"K0": K0, "K1": K1})


# ---------------------------------------------------------------------------------------------------
# train steps


def _planar_depth_batch(size=64, shift_px=3.0, depth=4.0, f=60.0):
    """A fronto-parallel plane at `depth` seen by two cameras `shift_px` px apart horizontally: every
    image0 pixel x lands at x + shift_px in image1 (depth + pose GT, no homography in the batch)."""
    rng = np.random.default_rng(1)
    im0 = rng.uniform(size=(2, size, size)).astype(np.float32)
    im1 = np.roll(im0, int(shift_px), axis=2)
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], np.float32)
    T01, T10 = np.eye(4, dtype=np.float32), np.eye(4, dtype=np.float32)
    T01[0, 3], T10[0, 3] = shift_px * depth / f, -shift_px * depth / f
    d = np.full((2, size, size), depth, np.float32)
    return {"image0": im0, "image1": im1, "depth0": d, "depth1": d, "K0": np.stack([K] * 2),
            "K1": np.stack([K] * 2), "T_0to1": np.stack([T01] * 2), "T_1to0": np.stack([T10] * 2)}


@pytest.mark.slow
def test_depth_pose_batch_trains_with_the_epipolar_loss():
    """A train step of TopicFM+ on a depth + pose batch: the fine loss is the epipolar one (F from K and
    T), positive and finite on the GT-correct slots, with finite gradients."""
    cfg = preset("plus_small")
    tc = TrainConfig(batch_size=2, lr=1e-3, warmup_steps=1)
    mesh = make_mesh(1)
    batch = _planar_depth_batch()
    state = replicate(create_state(cfg, tc), mesh)
    state, m = jit_train_step(cfg, tc, mesh)(state, shard_batch(batch, mesh))
    m = jax.device_get(m)
    assert m["n_gt"] > 0 and m["n_fine"] > 0, m
    assert all(np.isfinite(float(v)) for v in m.values()) and m["loss_f"] > 0, m
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(jax.device_get(state.params)))


@pytest.mark.slow
def test_loss_and_aux_takes_the_temperature_from_the_step():
    """With a schedule the step sets the temperature: after the schedule's end the loss is the constant-0.1
    loss, before it the fine loss differs (the coarse loss does not depend on it). The two programs are
    compiled apart (the step traced, or no step), so "the same" is to float32 rounding: XLA may fuse
    them differently (it does with the test suite's compiler flags, conftest.py)."""
    const = preset("plus_small")
    sched = with_loss(const, detector_temperature_start=2.0, detector_temperature_steps=5)
    src = make_source("synthetic", size=(64, 64), seed=2, length=4)
    batch = {k: jnp.asarray(np.stack([src[0][k], src[1][k]])) for k in src[0]}
    v = init_variables(const, jax.random.PRNGKey(0))
    rng = jax.random.PRNGKey(1)
    run_sched = jax.jit(lambda s: loss_and_aux(v["params"], v["batch_stats"], batch, rng, sched, s)[1][0])
    base = jax.device_get(jax.jit(lambda: loss_and_aux(v["params"], v["batch_stats"], batch, rng, const)[1][0])())
    late, early = (jax.device_get(run_sched(jnp.int32(s))) for s in (7, 0))
    assert float(late["detector_temperature"]) == np.float32(0.1)
    assert float(early["detector_temperature"]) == np.float32(2.0)
    for k in base:
        np.testing.assert_allclose(float(late[k]), float(base[k]), rtol=1e-6, err_msg=k)
    np.testing.assert_allclose(float(early["loss_c"]), float(base["loss_c"]), rtol=1e-6)
    assert abs(float(early["loss_f"]) - float(base["loss_f"])) > 1e-3 * abs(float(base["loss_f"])), (early, base)


@pytest.mark.slow
def test_small_fast_overfits_two_pairs():
    """A small TopicFM-fast overfits two synthetic pairs: the thresholds of test_training's
    test_small_overfits_two_pairs (loss / 5 in 60 steps, >= 10 coarse matches, precision > 0.7), with the
    sym_epi fine loss in the total; the detector temperature anneals 1.0 -> 0.1 over 40 steps (with the
    constant 0.1 the fine loss after 60 steps is about 3x higher) and each step's temperature is the schedule's."""
    cfg = with_loss(small_fast(), detector_temperature_start=1.0, detector_temperature_steps=40)
    tc = TrainConfig(batch_size=2, lr=2e-3, warmup_steps=1)
    mesh = make_mesh(1)
    src = make_source("synthetic", size=(96, 128), seed=1, length=64)
    step = jit_train_step(cfg, tc, mesh)
    batch = {k: np.stack([src[0][k], src[1][k]]) for k in src[0]}
    state, hist = replicate(create_state(cfg, tc), mesh), []
    for k in range(60):
        state, m = step(state, shard_batch(batch, mesh))
        m = jax.device_get(m)
        assert np.isfinite(m["grad_norm"]) and np.isfinite(m["loss"]) and m["loss_f"] > 0, m
        assert float(m["detector_temperature"]) == pytest.approx(max(0.1, 0.1 ** (k / 40)), rel=1e-5)
        hist.append(m)
    losses = [float(m["loss"]) for m in hist]
    # the median of the last 10 steps: single steps spike by 1.5x at this lr, so the last step alone
    # passes or fails with the float32 summation order (e.g. the convolution library)
    assert np.median(losses[-10:]) < losses[0] / 5, f"loss {losses[0]:.3f} -> {losses[-10:]}"
    fine = [float(m["loss_f"]) for m in hist]
    assert np.mean(fine[-5:]) < fine[0] / 2, f"loss_f {fine[0]:.3f} -> {fine[-5:]}"
    v = held_out_scores({"params": state.params, "batch_stats": state.batch_stats},
                        cfg.replace(match=dataclasses.replace(cfg.match, thr=0.05)), src, [0, 1])
    assert v["n_matches"] >= 10 and v["precision"] > 0.7, v


@pytest.mark.slow
def test_train_py_preset_fast_on_synthetic_pairs(tmp_path):
    """`train.py --preset fast --data synthetic`: the published TopicFM-fast dims train (finite losses, a
    positive sym_epi fine loss) and the run records the plus config."""
    ck = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "train.py"), "--preset", "fast", "--data", "synthetic", "--size", "64x96",
           "--steps", "2", "--batch-size", "2", "--val-pairs", "0", "--save-every", "100000", "--ckpt-dir", str(ck),
           "--no-progress", "--workers", "1"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=dict(os.environ))
    assert r.returncode == 0, r.stderr[-3000:]
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["step"] == 2
    assert all(np.isfinite(last[k]) for k in ("loss", "loss_c", "loss_t", "loss_f", "grad_norm")), last
    assert last["loss_f"] > 0 and last["n_fine"] > 0, last
    model = json.loads((ck / "config.json").read_text())["model"]
    assert model["generation"] == "plus" and model["coarse"]["attention"] == "full"
