"""Backend-aware work split (`chunks.resolve_execution`): the GPU/TPU settings (everything in one pass),
run here on the CPU, give the matches of the CPU settings; a network lowered for an accelerator has no
serial loop left; exports carry each platform's settings."""

import dataclasses
import json

import cv2
import jax
import numpy as np
import pytest

from topicfm_jax.config import ConfigError, ExecutionConfig, ModelConfig, preset
from topicfm_jax.inference.export import MAGIC, export_matcher, load_exported, split_header
from topicfm_jax.inference.matcher import Matcher
from topicfm_jax.inference.network import network_fn, network_specs, pairs_per_pass
from topicfm_jax.models import coarse
from topicfm_jax.utils.chunks import (
    ACCELERATOR_EXECUTION,
    CPU_EXECUTION,
    execution_settings,
    platform_kind,
    resolve_execution,
)

ASSETS = "topicfm_jax/assets/san_marco_{}.jpg"


def test_settings_by_platform():
    cfg = preset("outdoor")
    assert execution_settings(cfg, "cpu") == CPU_EXECUTION
    for p in ("gpu", "cuda", "rocm", "tpu"):
        assert platform_kind(p) == "accelerator" and execution_settings(cfg, p) == ACCELERATOR_EXECUTION
    # the CPU values are the module defaults the CPU path always had
    assert (CPU_EXECUTION["coarse_rows"], CPU_EXECUTION["coarse_col_tile"], CPU_EXECUTION["coarse_keep_bytes"]) == (
        coarse.ROWS_PER_BLOCK, coarse.COL_TILE, coarse.KEEP_BYTES)
    assert execution_settings(cfg) == CPU_EXECUTION and pairs_per_pass(cfg) == 1  # this machine
    # explicit settings win on every backend
    mine = cfg.replace(pairs_per_pass=2, fine=dataclasses.replace(cfg.fine, chunk=64),
                       execution=ExecutionConfig(token_chunk=0, coarse_rows=1024))
    s = execution_settings(mine, "cuda")
    assert (s["pairs_per_pass"], s["fine_chunk"], s["token_chunk"], s["coarse_rows"]) == (2, 64, 0, 1024)
    assert s["coarse_col_tile"] == 0
    r = resolve_execution(mine, "cpu")
    assert (r.fine.chunk, r.execution.coarse_col_tile, r.execution.coarse_keep_bytes) == (64, 8192, 1 << 28)
    assert resolve_execution(r, "tpu") == r  # a resolved config is left as it is


def test_config_round_trip_and_legacy_chunk():
    cfg = preset("lite").replace(execution=ExecutionConfig(coarse_rows=512))
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    # configs written before the split became backend-aware hold the old fixed fine chunk, 128: it
    # meant "the default", so it reads back as None (by backend), and such runs still resume
    d = preset("lite").to_dict()
    d["fine"]["chunk"] = 128
    d.pop("execution"), d.pop("precision")
    assert ModelConfig.from_dict(d) == preset("lite")
    d["fine"]["chunk"] = 64
    assert ModelConfig.from_dict(d).fine.chunk == 64
    with pytest.raises(ConfigError, match="execution.coarse_rows must be >= 0"):
        preset("lite").replace(execution=ExecutionConfig(coarse_rows=-1))


@pytest.fixture(scope="module")
def images():
    return [cv2.imread(ASSETS.format(k), cv2.IMREAD_GRAYSCALE) for k in (0, 1)]


def _valid(out, k):
    v = np.asarray(out.valid[k])
    return {(int(i), int(j)): s for s, (i, j) in enumerate(zip(np.asarray(out.i_ids[k]), np.asarray(out.j_ids[k])))
            if v[s]}


@pytest.mark.slow
def test_accelerator_settings_on_cpu_give_the_cpu_matches(images):
    """The shipped model, two pairs in one batch (one padded), CPU settings against the GPU/TPU ones."""
    a, b = images
    small = cv2.resize(b, (b.shape[1] * 3 // 4, b.shape[0] * 3 // 4))
    pairs = [(a, b), (small, a)]
    m = Matcher.default()
    cpu = m._with_cfg(resolve_execution(m.cfg, "cpu"))
    acc = m._with_cfg(resolve_execution(m.cfg, "gpu"))
    assert acc.cfg.fine.chunk == 0 and acc.cfg.execution.token_chunk == 0 and acc.cfg.pairs_per_pass == 0
    oc, info = cpu.match_batch_raw(pairs)
    oa, _ = acc.match_batch_raw(pairs)
    for k in range(len(info)):
        sc, sa = _valid(oc, k), _valid(oa, k)
        assert len(sc) > 100 and sc.keys() == sa.keys(), (len(sc), len(sa))
        kc = np.asarray(oc.keypoints1[k])[list(sc.values())]
        ka = np.asarray(oa.keypoints1[k])[[sa[c] for c in sc]]
        shift = np.abs(kc - ka).max()
        print(f"pair {k}: {len(sc)} matches, equal sets, keypoint shift max {shift:.2e} px")
        assert shift < 1e-3, shift  # GEMM blocking differs: float32 rounding only
        np.testing.assert_array_equal(np.asarray(oc.topic_map0[k]), np.asarray(oa.topic_map0[k]))
        np.testing.assert_allclose(np.asarray(oc.confidence[k]), np.asarray(oa.confidence[k]), rtol=1e-4,
                                   atol=1e-6)


def _loops(cfg, batch=2):
    m = Matcher.random("small")
    text = jax.jit(network_fn(cfg)).lower(m.variables, *network_specs(batch, (128, 160), (128, 160))).as_text()
    return text.count("stablehlo.while")


@pytest.mark.slow
def test_lowered_for_an_accelerator_there_is_no_serial_loop():
    cfg = preset("small")
    assert _loops(resolve_execution(cfg, "cpu")) >= 4  # pairs, topic-attention chunks, coarse blocks
    assert _loops(resolve_execution(cfg, "tpu")) == 0


@pytest.mark.slow
def test_export_for_another_platform_takes_its_settings(tmp_path):
    m = Matcher.random("small", threshold=0.0)
    shape = (128, 160)
    blob = export_matcher(m.variables, m.cfg, shape, shape, 1, platforms=("cuda",))
    meta, raw = split_header(blob)
    assert blob.startswith(MAGIC) and meta["platforms"] == ["cuda"]
    assert meta["execution"] == {"cuda": ACCELERATOR_EXECUTION} and meta["precision"] == "exact"
    assert jax.export.deserialize(bytearray(raw)).mlir_module().count("stablehlo.while") == 0

    both = export_matcher(m.variables, m.cfg, shape, shape, 1, platforms=("cpu", "cuda"))
    path = tmp_path / "both.jaxexp"
    path.write_bytes(both)
    run = load_exported(path)
    assert run.metadata["execution"] == {"cpu": CPU_EXECUTION, "cuda": ACCELERATOR_EXECUTION}
    assert ModelConfig.from_dict(run.metadata["config"]).coarse == m.cfg.coarse
    json.dumps(run.metadata)
    rng = np.random.default_rng(0)
    im0, im1 = (rng.uniform(size=(1, *shape)).astype(np.float32) for _ in range(2))
    got = run(im0, im1)  # this CPU runs the CPU branch
    want = jax.jit(network_fn(m.cfg))(m.variables, im0, im1, *(np.ones((1, 16, 20), bool),) * 2)
    v = np.asarray(want.valid)
    assert v.sum() > 0
    np.testing.assert_array_equal(got["valid"], v)
    np.testing.assert_allclose(got["keypoints1"], np.asarray(want.keypoints1), atol=1e-4)

    # a raw jax.export file (no header) still loads, with empty metadata
    (tmp_path / "raw.jaxexp").write_bytes(split_header(both)[1])
    assert load_exported(tmp_path / "raw.jaxexp").metadata == {}


def _train_loss_loops(cfg):
    from topicfm_jax.config import TrainConfig
    from topicfm_jax.data.sources import make_source
    from topicfm_jax.data.synthetic import collate
    from topicfm_jax.training.step import create_state, loss_and_aux

    src = make_source("synthetic", size=(64, 96), seed=0, length=2)
    batch = collate([src[i] for i in range(2)])
    st = create_state(cfg, TrainConfig(batch_size=2, lr=1e-3, warmup_steps=1))
    fn = jax.grad(lambda p: loss_and_aux(p, st.batch_stats, batch, jax.random.PRNGKey(0), cfg)[0])
    return jax.jit(fn).lower(st.params).as_text().count("stablehlo.while")


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_training_runs_the_fine_slots_in_one_pass():
    """The train step's fine stage is one pass whatever fine.chunk says (a chunked scan only slows the
    backward there); at inference the chunk still applies (test_model's chunked-fine test)."""
    cfg = preset("small")
    assert _train_loss_loops(cfg.replace(fine=dataclasses.replace(cfg.fine, chunk=8))) == _train_loss_loops(
        cfg.replace(fine=dataclasses.replace(cfg.fine, chunk=0)))
