"""Training: overfitting, finite gradients, Gumbel sampling, optimiser schedule, checkpoints, resume,
run settings (RunConfig), the loop in-process and train.py."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_train_py, xla_flags

from topicfm_jax.checkpoint import CheckpointError, TrainCheckpoints, load_model
from topicfm_jax.config import TrainConfig, preset
from topicfm_jax.data.loader import Loader
from topicfm_jax.data.sources import make_source
from topicfm_jax.data.synthetic import collate
from topicfm_jax.models.topic import gumbel_top_k
from topicfm_jax.parallel import make_mesh, replicate, shard_batch
from topicfm_jax.training.step import create_state, jit_train_step, learning_rate_schedule
from topicfm_jax.training.validation import held_out_scores

SIZE = (96, 128)
CFG = preset("small")
TC = TrainConfig(batch_size=2, lr=2e-3, warmup_steps=1)


@pytest.fixture(scope="module")
def setup():
    mesh = make_mesh(1)
    src = make_source("synthetic", size=SIZE, seed=1, length=64)
    return mesh, src, jit_train_step(CFG, TC, mesh)


def fresh(mesh):
    return replicate(create_state(CFG, TC), mesh)


@pytest.mark.slow
def test_small_overfits_two_pairs(setup):
    mesh, src, step = setup
    batch = collate([src[0], src[1]])
    state, losses = fresh(mesh), []
    for _ in range(60):
        state, m = step(state, shard_batch(batch, mesh))
        m = jax.device_get(m)
        assert np.isfinite(m["grad_norm"]) and np.isfinite(m["loss"])
        losses.append(float(m["loss"]))
    assert losses[-1] < losses[0] / 5, f"loss {losses[0]:.3f} -> {losses[-1]:.3f}"
    # its coarse matches on those pairs are mostly correct by the GT
    v = held_out_scores({"params": state.params, "batch_stats": state.batch_stats}, CFG.replace(
        match=CFG.match.__class__(**{**CFG.match.__dict__, "thr": 0.05})), src, [0, 1])
    assert v["n_matches"] >= 10 and v["precision"] > 0.7, v


@pytest.mark.slow
def test_no_ground_truth_gives_finite_loss_and_gradients(setup):
    mesh, src, step = setup
    s = src[0]
    batch = collate([s, s])
    batch["H_0to1"] = np.stack([np.array([[1, 0, 5000], [0, 1, 5000], [0, 0, 1]], np.float32)] * 2)
    state, m = step(fresh(mesh), shard_batch(batch, mesh))
    m = jax.device_get(m)
    assert m["n_gt"] == 0
    assert np.isfinite(m["loss"]) and np.isfinite(m["grad_norm"])
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))


def test_gumbel_top_k_follows_theta():
    theta = jnp.asarray([0.5, 0.25, 0.15, 0.1])
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    first = np.asarray(jax.vmap(lambda k: gumbel_top_k(k, theta, 1))(keys))[:, 0]
    freq = np.bincount(first, minlength=4) / len(first)
    np.testing.assert_allclose(freq, np.asarray(theta), atol=0.015)
    two = np.asarray(jax.vmap(lambda k: gumbel_top_k(k, theta, 2))(keys))
    assert np.all(two[:, 0] != two[:, 1])  # without replacement
    incl = np.array([(two == t).any(1).mean() for t in range(4)])
    # inclusion probability of a 2-draw without replacement, computed exactly
    th = np.asarray(theta)
    exact = np.array([th[t] + sum(th[u] * th[t] / (1 - th[u]) for u in range(4) if u != t) for t in range(4)])
    np.testing.assert_allclose(incl, exact, atol=0.015)
    zero = np.asarray(jax.vmap(lambda k: gumbel_top_k(k, jnp.asarray([0.0, 0.7, 0.3, 0.0]), 2))(keys[:500]))
    assert set(np.unique(zero)) == {1, 2}  # zero-probability topics are never drawn before others


def test_schedule_warmup_and_milestones():
    tc = TrainConfig(batch_size=8, warmup_steps=100, warmup_ratio=0.1, milestones=(200, 300), gamma=0.5)
    f = learning_rate_schedule(tc)
    base = 1e-2 * 8 / 64
    assert tc.base_lr == pytest.approx(base)
    assert float(f(0)) == pytest.approx(0.1 * base)
    assert float(f(50)) == pytest.approx(0.55 * base, rel=1e-5)
    assert float(f(150)) == pytest.approx(base)
    assert float(f(250)) == pytest.approx(base / 2)
    assert float(f(350)) == pytest.approx(base / 4)


@pytest.mark.slow  # 6 s or more on 2 cores (issue 41's --durations)
def test_fine_lr_scale_scales_only_the_fine_stage_updates():
    """--fine-lr-scale s: the fine network's and the 1/4-1/2 decoder's updates are s times those of
    the same optimiser without it (Adam's state is per parameter), every other update is unchanged;
    the flag reaches TrainConfig, and a run keeps its optimiser layout on resume."""
    from topicfm_jax.models.topicfm import init_variables
    from topicfm_jax.training import flags
    from topicfm_jax.training.resume import check_resumable
    from topicfm_jax.training.run_config import RunConfig, SetupError
    from topicfm_jax.training.step import fine_stage_mask, make_optimizer

    params = init_variables(CFG, jax.random.PRNGKey(0))["params"]
    mask = fine_stage_mask(params)
    bb = mask["backbone"]
    assert all(jax.tree.leaves(bb["layer1_outconv2"])) and all(jax.tree.leaves(mask["loftr_fine"]))
    assert not any(jax.tree.leaves(mask["loftr_coarse"])) and not any(jax.tree.leaves(bb["layer3_outconv2"]))
    assert not any(jax.tree.leaves(bb["layer1_0"]))  # the encoder also feeds the coarse map
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    grads = jax.tree.unflatten(tree, [1e-3 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])
    tc = TrainConfig(lr=1e-3, warmup_steps=0)
    updates = []
    for scale in (1.0, 4.0):
        tx = make_optimizer(dataclasses.replace(tc, fine_lr_scale=scale))
        state = tx.init(params)
        for _ in range(2):  # the second step has Adam's moments and the weight decay in it
            u, state = tx.update(grads, state, params)
        updates.append(u)
    for base, scaled, fine in zip(*(jax.tree.leaves(t) for t in (*updates, mask))):
        np.testing.assert_allclose(np.asarray(scaled), np.asarray(base) * (4.0 if fine else 1.0), rtol=1e-6, atol=1e-12)
    assert np.abs(np.asarray(jax.tree.leaves(updates[0])[0])).max() > 0

    args = flags.parse_args(["--steps", "3", "--ckpt-dir", "x", "--fine-lr-scale", "4"])
    assert flags.configs(args)[1].fine_lr_scale == 4.0
    old = {"model": CFG.to_dict(), "train": {"batch_size": 2}}  # recorded before the field existed: 1
    run = RunConfig(steps=9, resume=True)
    check_resumable(old, CFG, TrainConfig(), run, "runs/a")
    with pytest.raises(SetupError, match="--fine-lr-scale 1, .* --init runs/a for --fine-lr-scale 4"):
        check_resumable(old, CFG, TrainConfig(fine_lr_scale=4.0), run, "runs/a")
    scaled = {**old, "train": {"batch_size": 2, "fine_lr_scale": 4.0}}
    check_resumable(scaled, CFG, TrainConfig(fine_lr_scale=8.0), run, "runs/a")
    with pytest.raises(SetupError, match="resume it with a scale other than 1"):
        check_resumable(scaled, CFG, TrainConfig(), run, "runs/a")


def _params(state):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params))]


@pytest.mark.slow
def test_exact_resume_and_checkpoint_policy(setup, tmp_path):
    mesh, src, step = setup

    def run(state, loader, n):
        for _ in range(n):
            state, _ = step(state, shard_batch(next(loader), mesh))
        return state

    with Loader(src, 2, seed=3) as ld:
        straight = run(fresh(mesh), ld, 4)

    ck = TrainCheckpoints(tmp_path / "run", keep=2, best_metric="score")
    with Loader(src, 2, seed=3) as ld:
        s = run(fresh(mesh), ld, 2)
        ck.save(s, {"loader": ld.state()}, {"score": 0.5})
    ck.close()
    ck = TrainCheckpoints(tmp_path / "run", keep=2, best_metric="score")  # a new process, in effect
    restored, extra = ck.restore(create_state(CFG, TC))
    assert int(restored.step) == 2 and extra["loader"] == {"epoch": 0, "step_in_epoch": 2}
    with Loader(src, 2, seed=3, start=extra["loader"]) as ld:
        resumed = run(replicate(restored, mesh), ld, 2)
    for a, b in zip(_params(straight), _params(resumed), strict=True):
        np.testing.assert_array_equal(a, b)

    # keep-last-N and best-by-metric
    for k, score in zip(range(3, 6), (0.9, 0.1, 0.2), strict=True):
        ck.save(resumed.replace(step=jnp.asarray(k, jnp.int32)), {"loader": {}}, {"score": score})
    assert ck.last.all_steps() == [4, 5]
    assert ck.best.all_steps() == [3]

    # an interrupted save (a temporary folder that was never finalised) leaves step 5 loadable
    tmp = tmp_path / "run" / "last" / "6.orbax-checkpoint-tmp-1234567890"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "partial").write_bytes(b"\0" * 10)
    ck.close()
    ck = TrainCheckpoints(tmp_path / "run", keep=2)
    assert ck.latest_step() == 5
    st, _ = ck.restore(create_state(CFG, TC))
    assert int(st.step) == 5

    # the training directory loads as a model (best step) without a template
    ck.write_config({"model": CFG.to_dict()})
    cfg2, var = load_model(tmp_path / "run")
    assert cfg2 == CFG and set(var) == {"params", "batch_stats"}
    # a step by number from best/ too (step 3 left last/), and a missing one names both folders
    assert set(ck.restore_variables(3)) == {"params", "batch_stats"}
    with pytest.raises(CheckpointError, match=r"no step 7 .*have \[4, 5\].*have \[3\]"):
        ck.restore_variables(7)

    # an incompatible model is refused with a clear message
    with pytest.raises(CheckpointError, match="does not fit"):
        ck.restore(create_state(preset("lite"), TC))
    ck.close()


def test_train_py_errors(tmp_path, capsys):
    train = load_train_py()

    assert train.main(["--steps", "1", "--ckpt-dir", str(tmp_path / "a"), "--data-dir", str(tmp_path / "nope")]) == 2
    assert "not a directory of photos" in capsys.readouterr().err
    assert train.main(["--steps", "1", "--ckpt-dir", str(tmp_path / "b"), "--data", "megadepth"]) == 2
    assert "needs --data-dir" in capsys.readouterr().err


MULTI = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from topicfm_jax.config import TrainConfig, preset
    from topicfm_jax.data.sources import make_source
    from topicfm_jax.data.synthetic import collate
    from topicfm_jax.parallel import make_mesh, replicate, shard_batch
    from topicfm_jax.training.step import create_state, jit_train_step
    cfg, tc = preset("small"), TrainConfig(batch_size=8, lr=1e-3, warmup_steps=1)
    src = make_source("synthetic", size=(64, 96), seed=2, length=8)
    batch = collate([src[i] for i in range(8)])
    out = {}
    for n in (1, 8):
        mesh = make_mesh(n)
        state, m = jit_train_step(cfg, tc, mesh)(replicate(create_state(cfg, tc), mesh), shard_batch(batch, mesh))
        if n == 8:
            assert len(state.params["backbone"]["conv1"]["kernel"].sharding.device_set) == 8
        leaves = [np.asarray(x).ravel() for x in jax.tree.leaves(jax.device_get(state.params))]
        bs = [np.asarray(x).ravel() for x in jax.tree.leaves(jax.device_get(state.batch_stats))]
        out[n] = (float(m["loss"]), np.concatenate(leaves), np.concatenate(bs), float(m["grad_norm"]))
    dl = abs(out[1][0] - out[8][0]) / abs(out[1][0])
    dp = float(np.abs(out[1][1] - out[8][1]).max())
    db = float(np.abs(out[1][2] - out[8][2]).max())
    frac = float((np.abs(out[1][1] - out[8][1]) > 1e-6).mean())
    dg = abs(out[1][3] - out[8][3]) / out[1][3]
    print(json.dumps({"loss1": out[1][0], "loss8": out[8][0], "dl": dl, "dp": dp, "db": db, "frac": frac, "dg": dg}))
""")


@pytest.mark.slow
def test_eight_simulated_devices_match_one():
    env = dict(os.environ, XLA_FLAGS=xla_flags("--xla_force_host_platform_device_count=8"), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", MULTI], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    import json

    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["dl"] < 1e-4, res
    assert res["dg"] < 1e-4, res  # the gradient
    # Parameters after one AdamW step: the first step moves each weight by about lr * sign(grad), so a
    # weight whose gradient is ~0 may move differently under a different summation order; all but a
    # tiny fraction agree to 1e-6, and none by more than 2 * lr.
    assert res["frac"] < 1e-3 and res["dp"] <= 2e-3, res
    assert res["db"] < 1e-4, res  # BatchNorm statistics over the global batch


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory):
    """One persistent compilation cache for this module's train.py subprocesses: they all compile the
    same small step, so only the first pays for it."""
    return tmp_path_factory.mktemp("jax_cache")


def _train_small(root, ck, *extra, env=None, steps=100000, cache=None):
    cmd = [sys.executable, str(root / "train.py"), "--preset", "small", "--size", "64x96", "--steps", str(steps),
           "--batch-size", "2", "--val-pairs", "0", "--save-every", "100000", "--ckpt-dir", str(ck), "--no-progress",
           "--workers", "1", *extra]
    cached = {} if cache is None else {"JAX_COMPILATION_CACHE_DIR": str(cache),
                                       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                                       "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    return subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600,
                          env={**os.environ, **cached, **(env or {})})


@pytest.mark.slow
@pytest.mark.parametrize("at", ["0:TERM", "2:INT"])
def test_train_py_saves_when_stopped_during_a_step(tmp_path, at, jax_cache):
    """A signal that lands while a step runs (dispatched, state donated, results not yet taken; at step
    0 also during its compilation) lets the step finish, then saves at the step reached and exits 130;
    the run resumes from there (and --resume with checkpoints present does not even read --init)."""
    root = Path(__file__).resolve().parents[2]
    ck = tmp_path / "run"
    r = _train_small(root, ck, env={"TOPICFM_TEST_SIGNAL_AT": at}, cache=jax_cache)
    assert r.returncode == 130, r.stderr[-3000:]
    assert "stopping after the step in flight" in r.stderr and "saving" in r.stdout + r.stderr
    reached = int(at.split(":")[0]) + 1  # the step in flight finished
    assert TrainCheckpoints(ck).last.all_steps() == [reached]
    if at.endswith("TERM"):
        r = _train_small(root, ck, "--resume", "--init", str(tmp_path / "no_such_model"), steps=reached + 1,
                         cache=jax_cache)
        assert r.returncode == 0, r.stderr[-3000:]
        assert f"resumed from step {reached}" in r.stdout and "is not used" in r.stdout
        assert TrainCheckpoints(ck).last.all_steps() == [reached, reached + 1]


@pytest.mark.slow
def test_train_py_second_signal_aborts(tmp_path, jax_cache):
    """The second signal aborts at once, without saving."""
    root = Path(__file__).resolve().parents[2]
    ck = tmp_path / "run"
    r = _train_small(root, ck, env={"TOPICFM_TEST_SIGNAL_AT": "1:TERM,1:TERM"}, cache=jax_cache)
    assert r.returncode == 130, r.stderr[-3000:]
    assert "aborted at step 1 without saving" in r.stderr
    assert TrainCheckpoints(ck).last.all_steps() == []


@pytest.mark.slow
def test_train_py_init_starts_from_a_model_folder(tmp_path, jax_cache):
    """--init DIR: the run starts from DIR's weights with a fresh optimiser (step 0), also with --resume
    when --ckpt-dir is new; a model of another preset is refused."""
    root = Path(__file__).resolve().parents[2]
    exp = tmp_path / "exported"
    r = _train_small(root, tmp_path / "a", "--export", str(exp), "--seed", "3", steps=1, cache=jax_cache)
    assert r.returncode == 0, r.stderr[-3000:]
    _, want = load_model(exp)
    ck = tmp_path / "b"
    r = _train_small(root, ck, "--init", str(exp), "--resume", "--seed", "0", steps=1, cache=jax_cache)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((ck / "config.json").read_text())["init"] == str(exp.resolve())
    got = TrainCheckpoints(ck).restore_variables(1)
    fresh = create_state(preset("small"), TrainConfig(seed=0)).params
    leaves = lambda t: [np.asarray(x) for x in jax.tree.leaves(t)]
    # one AdamW step at the warm-up lr (3e-5) moves each weight by about that much
    assert all(np.allclose(a, b, atol=1e-4) for a, b in zip(leaves(got["params"]), leaves(want["params"])))
    assert not all(np.allclose(a, b, atol=1e-3) for a, b in zip(leaves(got["params"]), leaves(fresh)))
    r = subprocess.run([sys.executable, str(root / "train.py"), "--preset", "lite", "--init", str(exp), "--steps", "1",
                        "--ckpt-dir", str(tmp_path / "c")], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "differs from --preset lite" in r.stderr


@pytest.mark.parametrize("args,message", [
    (["--lr", "-0.1"], "--lr: -0.1 is not a positive number"),
    (["--steps", "0"], "--steps: 0 is not a positive integer"),
    (["--steps", "-5"], "--steps: -5 is not a positive integer"),
    (["--batch-size", "0"], "--batch-size: 0 is not a positive integer"),
    (["--size", "abc"], "--size: 'abc' is not HxW"),
    (["--size", "100x320"], "multiples of 16"),
    (["--warp-scale", "2,1"], "need 0 < low <= high"),
    (["--milestones", "500,100"], "positive and increasing"),
    (["--warp-perspective", "0.3"], "max_perspective must lie in [0, 0.25)"),
    (["--warp-mild-fraction", "1.5"], "--warp-mild-fraction: 1.5 is not a number in [0, 1]"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--export", str(Path(__file__).resolve().parents[2] / "topicfm_jax" / "weights" / "lite")], "is not empty"),
])
def test_train_py_refuses_invalid_settings(tmp_path, capsys, args, message):
    """Every invalid setting ends in one line and exit 2, before any training or writing."""
    train = load_train_py()

    base = {"--steps": "3", "--ckpt-dir": str(tmp_path / "run")}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    argv = [x for kv in base.items() for x in kv]
    try:
        rc = train.main(argv)
    except SystemExit as e:  # argparse's own exit
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and message in err, err
    assert "Traceback" not in err and not (tmp_path / "run").exists()


def _photo_dir(root: Path, good: int, extra: dict[str, bytes]) -> Path:
    import cv2
    from skimage import data

    root.mkdir()
    for k, name in enumerate(("camera", "coins", "astronaut")[:good]):
        cv2.imwrite(str(root / f"p{k}.png"), np.asarray(getattr(data, name)()))
    for name, content in extra.items():
        (root / name).write_bytes(content)
    return root


@pytest.mark.slow
def test_train_py_skips_unreadable_photos(tmp_path, jax_cache):
    """A text file named .jpg is reported at start-up and left out; a file with a JPEG signature that
    does not decode is skipped (and counted) when first read; training finishes and saves."""
    root = Path(__file__).resolve().parents[2]
    photos = _photo_dir(tmp_path / "photos", 1, {"bad.jpg": b"not an image\n",
                                                 "broken.jpg": b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4})
    ck = tmp_path / "run"
    r = _train_small(root, ck, "--data-dir", str(photos), "--epoch-length", "64", steps=6, cache=jax_cache)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "skipping 1 file(s) that are not readable images" in r.stderr and "bad.jpg" in r.stderr
    assert "failed to decode" in r.stderr and "broken.jpg" in r.stderr, r.stderr[-3000:]
    assert TrainCheckpoints(ck).last.all_steps()[-1] == 6
    (tmp_path / "only_bad").mkdir()
    (tmp_path / "only_bad" / "x.jpg").write_bytes(b"text")
    r = _train_small(root, tmp_path / "run2", "--data-dir", str(tmp_path / "only_bad"), steps=1)
    assert r.returncode == 2 and "none of the photo files can be read" in r.stderr, r.stderr[-2000:]


@pytest.mark.slow
def test_train_py_saves_on_an_unexpected_error_and_resumes_past_a_damaged_checkpoint(tmp_path, jax_cache):
    """An error in the loop saves the step reached (exit 1, the traceback shown); --resume skips a
    damaged newest checkpoint with a warning naming it and goes on from the newest intact one."""
    import shutil

    root = Path(__file__).resolve().parents[2]
    ck = tmp_path / "run"
    r = _train_small(root, ck, "--save-every", "1", env={"TOPICFM_TEST_FAIL_AT": "3"}, cache=jax_cache)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "test failure injected" in r.stderr and "saved a checkpoint at step 3" in r.stderr
    assert TrainCheckpoints(ck).last.all_steps() == [1, 2, 3]
    state_dir = ck / "last" / "3" / "state"
    shutil.rmtree(state_dir)
    state_dir.mkdir()  # the step's folder is there, its arrays are gone
    r = _train_small(root, ck, "--resume", "--save-every", "1", steps=4, cache=jax_cache)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"checkpoint {ck / 'last' / '3'} does not restore" in r.stderr and "resumed from step 2" in r.stdout
    assert "going on from step 2" in r.stderr and len(list((ck / "damaged").iterdir())) == 1  # kept, not deleted
    assert TrainCheckpoints(ck).last.all_steps()[-2:] == [3, 4]


def test_data_dir_with_a_comma_in_its_name(tmp_path):
    """--data-dir repeated: each entry is a path as it is, commas included; one entry that is a folder
    is taken whole; a comma-separated list still works."""
    from topicfm_jax.data.sources import photo_sources

    a = _photo_dir(tmp_path / "a,b", 1, {})
    c = _photo_dir(tmp_path / "c", 2, {})
    assert len(photo_sources([str(a), str(c)])) == 3
    assert photo_sources(str(a)) == str(a)
    assert len(photo_sources(f"{c},skimage")) > 2
    with pytest.raises(FileNotFoundError, match="is not a directory of photos"):
        photo_sources([str(tmp_path / "a"), str(c)])


# --- run settings (RunConfig) and the loop in-process ------------------------------------------------


def test_flag_defaults_come_from_the_configs():
    """train.py's flags default to the dataclasses' defaults, and every RunConfig field has its flag."""
    from topicfm_jax.training import flags
    from topicfm_jax.training.run_config import RunConfig

    args = flags.parse_args(["--steps", "3", "--ckpt-dir", "x"])
    model, train_cfg, run = flags.configs(args)
    assert model == preset("small") and train_cfg == TrainConfig() and run == RunConfig(steps=3)
    dests = {a.dest for a in flags.build_parser()._actions}
    for f in dataclasses.fields(RunConfig):
        assert (f.name if f.name != "progress" else "no_progress") in dests, f.name
    args = flags.parse_args(["--steps", "3", "--ckpt-dir", "x", "--data-dir", "a,b", "--data-dir", "c",
                             "--warp-scale", "0.5,2", "--photometric", "strong", "--no-progress", "--keep", "1"])
    _, _, run = flags.configs(args)
    assert run.data_dir == ("a,b", "c") and run.warp_scale == (0.5, 2.0) and run.photometric == "strong"
    assert not run.progress and run.keep == 1 and run.source_dir() == ["a,b", "c"]
    model, _, _ = flags.configs(flags.parse_args(["--steps", "3", "--ckpt-dir", "x", "--loss-balance", "pair"]))
    assert model.loss.balance == "pair" and model.replace(loss=preset("small").loss) == preset("small")


def test_run_config_round_trip_and_checks():
    from topicfm_jax.training.run_config import RUN_KEY, RunConfig, RunConfigError, recorded_run_config

    run = RunConfig(steps=7, data_dir=("p", "q"), warp_scale=(0.5, 2.0), warp_rotation=60, val_pairs=0,
                    init="w", export="e", force=True, progress=False)
    back = RunConfig.from_dict(json.loads(json.dumps(run.to_dict())))
    assert back == run and back.geometry() == run.geometry() and back.geometry().max_rotation_deg == 60
    assert recorded_run_config({RUN_KEY: run.to_dict()}) == run
    assert RunConfig.from_dict({"steps": 5}) == RunConfig(steps=5)  # a record that lacks later fields
    assert recorded_run_config({"model": {}, "train": {}}) is None  # a run written before RUN_KEY
    with pytest.raises(RunConfigError, match="unknown run setting"):
        RunConfig.from_dict({"steps": 5, "nope": 1})
    for kw, field in [({"save_every": 0}, "save_every"), ({"val_pairs": -1}, "val_pairs"), ({"data": "x"}, "data"),
                      ({"warp_perspective": 0.3}, "warp_*"), ({"photometric": "loud"}, "photometric")]:
        with pytest.raises(RunConfigError) as e:
            RunConfig(steps=1, **kw)
        assert e.value.field == field, (kw, e.value)
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.steps = 3


def test_old_run_folder_config_resumes_and_compatibility_rules(tmp_path):
    """A config.json without the RunConfig (e.g. /work/runs/lite_v2's) passes the resume checks; another
    model or global batch is refused."""
    from topicfm_jax.training.resume import check_resumable
    from topicfm_jax.training.run_config import RunConfig, SetupError

    old = {"model": CFG.to_dict(), "train": {"batch_size": 2, "seed": 1}, "data": "synthetic", "processes": 1,
           "command": "python train.py ..."}
    run = RunConfig(steps=9, resume=True)
    check_resumable(old, CFG, TrainConfig(batch_size=2), run, tmp_path)
    check_resumable(None, CFG, TrainConfig(batch_size=2), run, tmp_path)
    with pytest.raises(SetupError, match="--batch-size 2 \\(global\\)"):
        check_resumable(old, CFG, TrainConfig(batch_size=4), run, tmp_path)
    with pytest.raises(SetupError, match="different model config than --preset lite"):
        check_resumable(old, preset("lite"), TrainConfig(batch_size=2), run.replace(preset="lite"), tmp_path)
    # the loss balance is the run's choice: a 'match' run goes on with --loss-balance pair, and back
    pair = CFG.replace(loss=dataclasses.replace(CFG.loss, balance="pair"))
    check_resumable(old, pair, TrainConfig(batch_size=2), run, tmp_path)
    check_resumable({**old, "model": pair.to_dict()}, CFG, TrainConfig(batch_size=2), run, tmp_path)
    other = CFG.replace(loss=dataclasses.replace(CFG.loss, balance="pair", topic_weight=2.0))
    with pytest.raises(SetupError, match="different model config"):
        check_resumable(old, other, TrainConfig(batch_size=2), run, tmp_path)


def test_loop_schedule_of_logs_validation_and_saves():
    from topicfm_jax.training import loop
    from topicfm_jax.training.run_config import RunConfig

    run = RunConfig(steps=25, val_every=10, save_every=4, val_pairs=2)
    assert [s for s in range(1, 26) if loop.should_log(s, 0, run)] == [1, 10, 20, 25]
    assert [s for s in range(6, 26) if loop.should_log(s, 5, run)] == [6, 10, 20, 25]  # resumed at 5
    assert [s for s in range(1, 26) if loop.should_validate(s, run)] == [10, 20, 25]
    assert not any(loop.should_validate(s, run.replace(val_pairs=0)) for s in range(1, 26))
    assert [s for s in range(1, 26) if loop.should_save(s, run, loop.should_validate(s, run))] == \
        [4, 8, 10, 12, 16, 20, 24, 25]


def test_data_layer_errors_name_its_parameters(tmp_path):
    for kw, message in [({}, "megadepth data needs data_dir"),
                        ({"data_dir": [str(tmp_path), str(tmp_path)]}, "takes one data_dir"),
                        ({"data_dir": str(tmp_path / "nope")}, r"\(data_dir\) is not a folder"),
                        ({"data_dir": str(tmp_path)}, "needs an index")]:
        with pytest.raises((FileNotFoundError, ValueError), match=message) as e:
            make_source("megadepth", **kw)
        assert "--" not in str(e.value)


@pytest.mark.slow
def test_loop_trains_saves_records_and_resumes_in_process(tmp_path, monkeypatch, capsys, caplog):
    """loop.train in this process: two steps with validation and saves, the RunConfig in config.json;
    then a folder whose config.json predates the RunConfig resumes, and a stop signal lands during a
    step (the test hook): the step finishes, the run saves there and returns 130. Its messages are
    log records (INFO), not prints."""
    import logging

    from topicfm_jax.training.loop import train
    from topicfm_jax.training.run_config import RUN_KEY, RunConfig, SetupError, recorded_run_config

    caplog.set_level(logging.INFO, logger="topicfm_jax.training.loop")
    tc = TrainConfig(batch_size=2, lr=1e-3, warmup_steps=1, image_hw=(64, 96))
    run = RunConfig(steps=2, epoch_length=16, workers=1, val_pairs=1, val_every=2, save_every=1, progress=False)
    ck = tmp_path / "run"
    assert train(CFG, tc, run, ck) == 0
    assert capsys.readouterr().out == ""

    def said():
        return [r.getMessage() for r in caplog.records if r.name == "topicfm_jax.training.loop"]

    assert json.loads(said()[-1])["step"] == 2 and said()[-2].startswith("step 2: ")
    ckpts = TrainCheckpoints(ck)
    assert ckpts.last.all_steps() == [1, 2] and (ck / "best").is_dir()
    ckpts.close()
    lines = [json.loads(x) for x in (ck / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines if "loss" in m] == [1, 2]
    assert [m["step"] for m in lines if "val_score" in m] == [2]
    assert {"val_precision", "val_n_matches", "val_auc5"} <= set(lines[-1])
    meta = json.loads((ck / "config.json").read_text())
    assert recorded_run_config(meta) == run and meta["train"]["image_hw"] == [64, 96] and "command" not in meta
    with pytest.raises(SetupError, match="already has checkpoints; pass --resume"):
        train(CFG, tc, run.replace(steps=3), ck)

    del meta[RUN_KEY]  # as a run folder written before the RunConfig was recorded
    (ck / "config.json").write_text(json.dumps(meta))
    monkeypatch.setenv("TOPICFM_TEST_SIGNAL_AT", "2:TERM")
    more = run.replace(steps=6, resume=True, val_pairs=0)
    caplog.clear()
    assert train(CFG, tc, more, ck, command="test") == 130
    assert said()[0].startswith("resumed from step 2") and said()[-1] == "stopped at step 3: saving"
    assert "stopping after the step in flight" in capsys.readouterr().err  # utils.stop's line
    ckpts = TrainCheckpoints(ck)
    assert ckpts.last.all_steps()[-1] == 3  # the step in flight finished, then the run saved
    ckpts.close()
    meta = json.loads((ck / "config.json").read_text())
    assert recorded_run_config(meta) == more and meta["command"] == "test"
