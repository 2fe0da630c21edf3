"""benchmarks/inference.py --quick on the small preset, in a subprocess: it runs, prints the tables and
writes a JSON whose numbers are sane (full match buffer, positive latencies, stage profile present), and
whose work counts agree with the multiply-adds the fine stage and the similarity GEMM must do."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from topicfm_jax.config import preset

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_benchmark_quick_runs(tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, "-m", "benchmarks.inference", "--preset", "small", "--quick", "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ms/pair med" in proc.stdout and "backbone" in proc.stdout and "matcher / bare FPN" in proc.stdout
    d = json.loads(out.read_text())
    assert d["env"]["preset"] == "small" and d["env"]["device"].startswith(("cpu", "gpu", "cuda"))
    r, r_all = d["results"]
    assert (r["fine"], r_all["fine"]) == ("valid", "all")  # fine stage on the matches, then on every slot
    assert "stages" not in r_all and r_all["size"] == r["size"]
    assert r["size"] == "160x128" and r["batch"] == 1
    assert r["buffer_slots"] == (128 // 8) * (160 // 8)  # the buffer holds every possible mutual NN
    assert 0 < r["fpn_median_ms"] and 0 < r["median_ms"] <= r["p90_ms"]
    assert r["ratio_matcher_fpn"] == r["median_ms"] / r["fpn_median_ms"]
    s = r["stages"]
    for k in ("backbone", "topicformer", "coarse_matching", "fine"):
        assert s[k] > 0, k
    assert r["compile_s"] > 0 and r["xla_mb"] > 0 and r["host_peak_rss_mb"] > 0

    # Work per pair (XLA cost analysis of loop-free forms) against a count by hand: each fine window
    # token goes through two layers of q, merge, 2C->2C and 2C->C MLP on its side and k, v on the
    # other (20 Cf^2), plus the two 25 x 25 attentions (4 WW Cf); the similarity GEMM is L S (C + 8).
    # Elementwise flops make XLA's figures a few percent larger. The chunked fine stage, its loop
    # body counted once, would be 2.5x off (128 of 320 slots).
    w, cfg = s["work_gmac"], preset("small")
    L, ww, cf, c = r["buffer_slots"], cfg.fine.window**2, cfg.fine.d_model, cfg.coarse.d_model
    fine = L * ww * (20 * cf * cf + 4 * ww * cf) / 1e9
    assert fine <= w["fine"] <= 1.1 * fine, (w["fine"], fine)
    sim = L * L * (c + 8) / 1e9
    assert sim <= w["coarse_matching"] <= 1.15 * sim, (w["coarse_matching"], sim)
    assert w["backbone"] > 0 and w["topicformer"] > 0
    assert d["env"]["gemm_gmac_s"] > 0 and "at GEMM" in proc.stdout
    assert r["work_floor"] > 1 and r["work_floor_at_gemm_rate"] > 1


@pytest.mark.slow  # ~1 min on 2 cores: 7 programs to compile
def test_train_throughput_profile_runs(tmp_path):
    """benchmarks/train_throughput.py --profile on the small preset at 64x96, the default (auto) path
    alone: every stage row present and timed, the whole step among them (`step_call`, which the plain
    throughput mode times too); no path ratio with one path. (The other path's programs only differ in
    the convolutions' kernel gradients, which test_conv checks against each other.)"""
    out = tmp_path / "train.json"
    cmd = [sys.executable, "-m", "benchmarks.train_throughput", "--presets", "small", "--size", "64x96",
           "--steps", "2", "--profile", "--paths", "auto", "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "backbone bwd" in proc.stdout and "the default (auto) path is" not in proc.stdout
    d = json.loads(out.read_text())
    (p,) = d["profiles"]
    f = p["fastest"]
    assert list(p["ms"]) == ["auto"] and "speedup" not in f and f["auto"]["pairs_per_s"] > 0
    ms = p["ms"]["auto"]
    assert ms["backbone fwd+bwd"] > ms["backbone fwd"] > 0 and ms["topicformer fwd"] > 0
    # backward passes do at least twice their forward's work; nested forwards (the whole loss holds the
    # backbone) are not ordered here: at 64x96 they differ by less than the timing noise
    assert ms["whole loss fwd+bwd"] > ms["whole loss fwd"] > 0
    assert ms["whole step"] == 1e3 * f["auto"]["step_s"]
    for row in ("backbone bwd", "topicformer bwd", "rest fwd (GT, losses, fine)", "optimiser + step overhead"):
        assert row in ms and np.isfinite(ms[row]), row


def test_learning_curve_plots_history_and_validation(tmp_path):
    from benchmarks import learning_curve

    hist = {"sift_auc5": 52.2, "phases": [{"name": "a", "pairs_seen": 2000, "dev_auc5": 45.4},
                                          {"name": "b", "pairs_seen": 4000, "dev_auc5": 47.0}]}
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text("\n".join(json.dumps(m) for m in (
        {"step": 10, "loss": 1.0}, {"step": 500, "val_auc5": 0.29}, {"step": 1000, "val_auc5": 0.31})))
    (tmp_path / "h.json").write_text(json.dumps(hist))
    xs, ys = learning_curve.validation_points(metrics, 2, 2000)
    assert xs == [3000, 4000] and ys == pytest.approx([29.0, 31.0])
    out = learning_curve.plot(hist, tmp_path / "curve.png", ((metrics, 2000),), 2, ((500, "data changed"),))
    assert out.stat().st_size > 10_000
    # two runs on the validation panel; offsets pair with --metrics in order, a missing one is 0
    assert learning_curve.pair_runs(["a/m.jsonl", "b/m.jsonl"], [2000]) == ((Path("a/m.jsonl"), 2000),
                                                                            (Path("b/m.jsonl"), 0))
    with pytest.raises(ValueError, match="one offset per run"):
        learning_curve.pair_runs(["a/m.jsonl"], [1, 2])
    # a run folder takes its run's colour from the dev panel: 'lite_v8' is v8, not v18
    assert [learning_curve.run_of_folder(f, ["v1", "v8", "v18"]) for f in ("lite_v8", "v18", "lite_v2")] == \
        ["v8", "v18", None]
    other = tmp_path / "run_b" / "metrics.jsonl"
    other.parent.mkdir()
    other.write_text(json.dumps({"step": 250, "val_auc5": 0.5}))
    both = tmp_path / "both.png"
    assert learning_curve.main([str(tmp_path / "h.json"), "--metrics", str(metrics), "--offset", "2000",
                                "--metrics", str(other), "--out", str(both)]) == 0
    assert both.stat().st_size > out.stat().st_size // 2
    with pytest.raises(SystemExit):
        learning_curve.main([str(tmp_path / "h.json"), "--metrics", str(metrics), "--offset", "1",
                             "--offset", "2", "--out", str(both)])
    assert learning_curve.parse_mark("2250:mild warps") == (2250, "mild warps")
    with pytest.raises(Exception, match="STEP:TEXT"):
        learning_curve.parse_mark("later:x")


def test_learning_curve_trend_fits_the_evaluations_from_a_pair_count(tmp_path, capsys):
    """The fitted line: only evaluations from --fit-from on, `"fit": false` left out; runs split by name."""
    from benchmarks import learning_curve

    phases = [{"name": "v1", "pairs_seen": 1000, "dev_auc5": 10.0},  # before fit_from
              {"name": "v2 step 500", "pairs_seen": 2000, "dev_auc5": 40.0, "shipped": False},
              {"name": "v2 step 1000", "pairs_seen": 4000, "dev_auc5": 44.0},
              {"name": "v3 step 500", "pairs_seen": 3000, "dev_auc5": 0.0, "fit": False},  # left out
              {"name": "v3 step 1000", "pairs_seen": 6000, "dev_auc5": 48.0, "shipped": False}]
    t = learning_curve.trend(phases, 2000)
    assert t["n"] == 3 and t["mean"] == pytest.approx(44.0)
    assert t["slope_per_1000"] == pytest.approx(2.0) and t["intercept"] == pytest.approx(36.0)
    assert [learning_curve.run_of(p) for p in phases] == ["v1", "v2", "v2", "v3", "v3"]
    with pytest.raises(ValueError, match="two evaluations from 5000"):
        learning_curve.trend(phases, 5000)
    hist = tmp_path / "history.json"
    hist.write_text(json.dumps({"sift_auc5": 52.2, "phases": phases}))
    out = tmp_path / "curve.png"
    assert learning_curve.main([str(hist), "--fit-from", "2000", "--extend-to", "8000", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert "3 evaluations, mean 44.0" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        learning_curve.main([str(hist), "--fit-from", "5000", "--out", str(out)])
    assert e.value.code == 2


def test_loss_curve_paths_compares_every_pair_by_window(capsys):
    """loss_curve_paths.compare: relative differences per pair of paths and window of steps (no training)."""
    from studies import loss_curve_paths as lc

    base = np.linspace(6.0, 2.0, 120)
    drift = np.where(np.arange(120) < 10, 0.0, 1e-3)  # the paths part after step 10
    res = {"preset": "lite", "paths": ["auto", "xla", "eigen"], "loss": {
        "auto": list(base * (1 + drift)), "xla": list(base), "eigen": list(base * (1 - drift))},
        "step_s": {"auto": [9.0, 1.0, 1.2], "xla": [9.0, 2.0, 2.2], "eigen": [9.0, 1.5, 1.5]}}
    cmp = lc.compare(res)
    assert list(cmp) == ["auto vs xla", "auto vs eigen", "xla vs eigen"]
    rows = cmp["auto vs xla"]
    assert list(rows) == ["1-1", "2-10", "11-50", "51-100", "101-120", "last50_mean"]  # windows cut at 120 steps
    assert rows["1-1"]["max"] == 0.0 and rows["2-10"]["max"] == 0.0
    assert rows["11-50"]["median"] == pytest.approx(1e-3, rel=1e-3)
    assert cmp["auto vs eigen"]["51-100"]["max"] == pytest.approx(2e-3, rel=1e-3)
    assert rows["last50_mean"]["xla"] == pytest.approx(base[-50:].mean())
    long = {**res, "paths": ["auto", "xla"], "loss": {"auto": [1.0] * 320, "xla": [1.0] * 319 + [1.5]}}
    tail = lc.compare(long)["auto vs xla"]
    assert list(tail)[-2:] == ["301-320", "last50_mean"] and tail["301-320"]["max"] == pytest.approx(0.4)
    text = lc.report(res, cmp)
    assert "auto 1.10 s, xla 2.10 s, eigen 1.50 s" in text  # medians without the compiling first step
    with pytest.raises(SystemExit):
        lc.main(["--paths", "auto"])  # one path: nothing to compare
    assert "give two or more" in capsys.readouterr().err


def test_bound_path_zeroes_only_the_kernel_gradients():
    """train_throughput.zero_kernel_grads (the `bound` path): inside it the kernel gradient of a GEMM-path
    conv is zeros and the input gradient is XLA's; outside it both are the real ones again."""
    import jax
    import jax.numpy as jnp

    from benchmarks import train_throughput as tt
    from topicfm_jax.models.conv import conv2d

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((1, 8, 10, 4)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((3, 3, 4, 5)), jnp.float32)

    def loss(path):
        return lambda x, k: jnp.sum(jnp.sin(conv2d(x, k, 1, 1, weight_grad=path)))

    dx_ref, dk_ref = jax.grad(loss("xla"), argnums=(0, 1))(x, k)
    with tt.zero_kernel_grads():
        dx, dk = jax.grad(loss("gemm"), argnums=(0, 1))(x, k)
    assert tt.PATHS[tt.BOUND][1] == "gemm"
    assert float(jnp.abs(dk).max()) == 0.0 and dk.shape == k.shape
    np.testing.assert_allclose(dx, dx_ref, rtol=1e-5, atol=1e-6)
    _, dk_after = jax.grad(loss("gemm"), argnums=(0, 1))(x, k)
    np.testing.assert_allclose(dk_after, dk_ref, rtol=1e-4, atol=1e-5)
    assert float(jnp.abs(dk_ref).max()) > 0


@pytest.mark.slow  # one small-preset train step compiled (~30 s on 2 cores)
def test_step_trace_sums_ops_by_stage(tmp_path):
    """benchmarks/step_trace.py: a profiler trace of the small preset's train step, summed per op, with
    each op labelled by the model scope it came from, forward and backward apart."""
    from benchmarks import step_trace

    res = step_trace.trace_step("small", (64, 96), 2, 1, top=10, trace_dir=str(tmp_path))
    assert Path(res["trace"]).is_file() and res["wall_ms"] > 0
    stages = res["stages"]
    for s in ("backbone fwd", "backbone bwd", "TopicFormer + dual softmax fwd", "TopicFormer + dual softmax bwd",
              "fine stage fwd", "fine stage bwd"):
        assert stages.get(s, 0) > 0, (s, stages)
    assert res["total_ms"] == pytest.approx(sum(stages.values()))
    assert res["total_ms"] == pytest.approx(sum(res["kinds"].values()))
    assert len(res["ops"]) == 10 and res["ops"][0]["ms"] >= res["ops"][-1]["ms"] > 0
    assert step_trace.stage_of("jit(train_step)/transpose(jvp(TopicFM.forward_train))/TopicFM.coarse/x") == (
        "TopicFormer + dual softmax bwd")
    assert step_trace.stage_of("jit(train_step)/jvp(TopicFM.forward_train)/TopicFM.extract/conv") == "backbone fwd"
    assert "small 64x96 batch 2" in step_trace.fmt(res)


def test_conv_gemm_floor_counts_the_backbone():
    """benchmarks/inference's bound for `fast` (--cpu-bf16): the backbone's convolutions at the GEMM rate of their
    im2col shapes, with bf16 operands and in float32. Its multiply-adds are the convolutions' (counted here
    from the layer shapes: per output pixel Cin * k * k * Cout), and the times are positive."""
    from benchmarks.inference import conv_gemm_floor

    cfg = preset("small")
    d0, d1, d2, d3 = cfg.backbone.block_dims
    i0, (h, w) = cfg.backbone.initial_dim, (64, 96)

    def macs(s, cin, k, cout):
        return (h // s) * (w // s) * cin * k * k * cout

    count = macs(2, 1, 7, i0)  # the stem
    cin, s = i0, 2
    for dim, stride in ((d0, 1), (d1, 2), (d2, 2), (d3, 2)):
        s *= stride
        count += macs(s, cin, 3, dim) + macs(s, dim, 3, dim)
        cin = dim
    for s, c_in, c_mid, c_out in ((8, d2, d3, d2), (4, d1, d2, d1), (2, d0, d1, d0)):
        count += macs(s, c_in, 1, c_mid) + macs(s, c_mid, 3, c_out) + macs(s, c_out, 3, c_out)
    out = conv_gemm_floor(cfg, (h, w), 2, 1, 1)
    assert out["gmac"] == pytest.approx(2 * count / 1e9, rel=1e-9)
    assert out["bf16_ms"] > 0 and out["f32_ms"] > 0


@pytest.mark.slow  # ~1 min on 2 cores: the lite matcher's programs at 320x240 and 160x128
def test_cpu_bf16_benchmark_quick(tmp_path):
    """benchmarks/inference.py --cpu-bf16 --quick: every variant timed (exact, fast, fast without the bf16
    convolutions, the PyTorch FPN in float32 and bf16, our backbone alone under both policies), the SfM-size
    part's two steps per policy adding up to its pair time, and the bound on `fast` made of its parts: the
    convolutions at the bf16 GEMM rate plus the rest of fast as measured, against exact. Runs on any CPU
    (without bf16 units `fast` is the old one, and the benchmark says so)."""
    pytest.importorskip("torch")
    import cv2

    images = tmp_path / "images"
    images.mkdir()
    for k in (0, 1):  # the SfM-size pair: the asset photos at 160x128
        im = cv2.imread(str(ROOT / "topicfm_jax" / "assets" / f"san_marco_{k}.jpg"))
        cv2.imwrite(str(images / f"{k:04d}.jpg"), cv2.resize(im, (160, 128), interpolation=cv2.INTER_AREA))
    out = tmp_path / "bf16.json"
    cmd = [sys.executable, "-m", "benchmarks.inference", "--cpu-bf16", "--quick", "--sfm-images", str(images),
           "--json", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("What bounds `fast` here") == 2 and "lite at 320x240" in proc.stdout
    d = json.loads(out.read_text())
    lite, sfm = d["results"]["lite"], d["results"]["sfm"]
    t = {k: v["median_ms"] for k, v in lite["times"].items()}
    assert set(t) == {"exact", "fast", "fast, no bf16 convs", "PyTorch FPN alone, float32",
                      "PyTorch FPN alone, bf16 autocast", "backbone alone, exact", "backbone alone, fast"}
    assert all(v > 0 for v in t.values())
    b = lite["bound"]
    assert b["rest_of_fast_ms"] == pytest.approx(t["fast"] - t["backbone alone, fast"])
    assert b["fast_floor_ms"] == pytest.approx(b["conv_gemms"]["bf16_ms"] + b["rest_of_fast_ms"])
    assert b["floor_vs_exact"] == pytest.approx(b["fast_floor_ms"] / t["exact"])
    assert b["conv_gemms"]["gmac"] > 0 and b["conv_gemms"]["bf16_ms"] > 0 and b["conv_gemms"]["f32_ms"] > 0
    st = sfm["times"]
    for pol in ("exact", "fast"):
        assert st[pol]["median_ms"] == pytest.approx(st[f"{pol}: extract both"]["median_ms"]
                                                     + st[f"{pol}: match_features"]["median_ms"])
    assert sfm["bound"]["fast_floor_ms"] == pytest.approx(sfm["bound"]["conv_gemms"]["bf16_ms"]
                                                          + st["fast: match_features"]["median_ms"])
    r = d["ratios"]
    assert r["lite_fast_vs_exact"] == pytest.approx(t["fast"] / t["exact"])
    assert r["sfm_fast_vs_exact"] == pytest.approx(st["fast"]["median_ms"] / st["exact"]["median_ms"])
