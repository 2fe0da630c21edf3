"""The `fast` policy on CPUs with bfloat16 units: detection (utils.cpu_features), the bf16 GEMM convolution
(models.conv.conv2d_bf16), where the policy uses it (precision.uses_bf16, ModelConfig.cpu_bf16), the
program it lowers to, and the --precision flags.

What the shipped model's matches do under it is measured in tests/test_precision.py (the `fast` rows:
with the bf16 convolutions on this machine's avx512_bf16 CPU the bounds there still hold) and
docs/matching.md.
"""

import argparse
import functools
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax import precision
from topicfm_jax.config import ConfigError, preset
from topicfm_jax.models.conv import MIN_GEMM_CIN, _conv, conv2d, conv2d_bf16
from topicfm_jax.utils import cpu_features
from topicfm_jax.utils.cpu_features import CpuFeatureError, bf16_flags, detect_bf16, env_override, parse_flags

EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9R14
flags\t\t: fpu vme sse sse2 avx2 avx512f avx512bw avx512_bf16 avx512_vnni
bugs\t\t: sysret_ss_attrs

processor\t: 1
flags\t\t: fpu vme sse sse2 avx2 avx512f avx512bw avx512_bf16 avx512_vnni
"""
SAPPHIRE = "flags\t\t: fpu avx512f amx_bf16 amx_tile amx_int8 avx512_bf16\n"
SKYLAKE = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f avx512bw avx512_vnni\n"
GRAVITON = "processor\t: 0\nFeatures\t: fp asimd aes sha2 crc32 bf16 i8mm\nCPU implementer\t: 0x41\n"


# --------------------------------------------------------------------------------------------
# detection
# --------------------------------------------------------------------------------------------

def test_cpuinfo_flags_are_parsed():
    assert {"avx512_bf16", "avx512f", "fpu"} <= parse_flags(EPYC) and "sysret_ss_attrs" not in parse_flags(EPYC)
    assert bf16_flags(parse_flags(EPYC)) == ("avx512_bf16",)
    assert bf16_flags(parse_flags(SAPPHIRE)) == ("avx512_bf16", "amx_bf16")
    assert bf16_flags(parse_flags(SKYLAKE)) == ()  # AVX-512 without the BF16 extension
    # ARM lists its features under `Features`; its `bf16` is not one of the x86 units the GEMMs were measured on
    assert "bf16" in parse_flags(GRAVITON) and bf16_flags(parse_flags(GRAVITON)) == ()
    assert parse_flags("") == frozenset() and parse_flags("no colon here\n:\n") == frozenset()


def test_environment_override():
    assert env_override({}) is None and env_override({cpu_features.ENV: " "}) is None
    for on in ("1", "on", "TRUE", "yes"):
        assert env_override({cpu_features.ENV: on}) is True
    for off in ("0", "off", "False", "no"):
        assert env_override({cpu_features.ENV: off}) is False
    with pytest.raises(CpuFeatureError, match="TOPICFM_CPU_BF16='maybe': use 1 .* 0 .* unset"):
        env_override({cpu_features.ENV: "maybe"})


def test_detection_from_a_cpuinfo_file(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text(EPYC)
    s = detect_bf16(str(f), {})
    assert (s.available, s.flags, s.source) == (True, ("avx512_bf16",), "cpuinfo")
    assert s.describe() == "yes (avx512_bf16, from /proc/cpuinfo)"
    assert detect_bf16(str(f), {cpu_features.ENV: "0"}).available is False  # forced off on a bf16 CPU
    f.write_text(SKYLAKE)
    assert detect_bf16(str(f), {}).available is False
    forced = detect_bf16(str(f), {cpu_features.ENV: "1"})
    assert forced.available and forced.source == "env" and "forced by TOPICFM_CPU_BF16" in forced.describe()
    # no /proc/cpuinfo (macOS, Windows): no bf16 path unless forced
    gone = detect_bf16(str(tmp_path / "missing"), {})
    assert (gone.available, gone.flags, gone.source) == (False, (), "none")
    assert detect_bf16(str(tmp_path / "missing"), {cpu_features.ENV: "on"}).available


def test_this_machine_is_detected_once():
    s = cpu_features.bf16_support()
    assert s is cpu_features.bf16_support()  # cached for the process
    assert cpu_features.cpu_bf16() == s.available
    with open("/proc/cpuinfo") as f:  # the test machines run Linux
        text = f.read()
    if cpu_features.env_override() is None:
        assert s.available == bool(bf16_flags(parse_flags(text)))


# --------------------------------------------------------------------------------------------
# the policy: where the bf16 GEMM convolutions apply
# --------------------------------------------------------------------------------------------

def test_policy_sites_and_forcing():
    lite = preset("lite")
    fast = lite.replace(precision="fast")
    assert not precision.uses_bf16(lite.replace(cpu_bf16=True), "conv")  # exact: never
    assert precision.uses_bf16(fast.replace(cpu_bf16=True), "conv")
    assert not precision.uses_bf16(fast.replace(cpu_bf16=False), "conv")
    assert precision.uses_bf16(fast.replace(cpu_bf16=False), "dense")  # the products of `fast` everywhere
    on_cpu = jax.default_backend() == "cpu" and cpu_features.cpu_bf16()
    assert precision.uses_bf16(fast, "conv") == on_cpu  # None: this machine decides
    # a program lowered for another platform (export): never on an accelerator, the CPU's answer on a CPU
    assert precision.resolve_cpu_bf16(fast.replace(cpu_bf16=True), "cuda").cpu_bf16 is False
    assert precision.resolve_cpu_bf16(fast.replace(cpu_bf16=True), "cpu").cpu_bf16 is True
    assert precision.resolve_cpu_bf16(fast, "cpu").cpu_bf16 is cpu_features.cpu_bf16()
    with pytest.raises(ConfigError, match="cpu_bf16 must be None .*, True or False"):
        lite.replace(cpu_bf16="yes")


# --------------------------------------------------------------------------------------------
# the convolution
# --------------------------------------------------------------------------------------------

# (H, W, Cin, Cout, kernel, stride, pad): the backbone's kinds (3x3 / 1, 3x3 / 2, 1x1), odd sizes, other
# kernels and strides (each phase of a stride-3 conv), and the gray 7x7 stem that stays an XLA conv
SHAPES = [(24, 32, 16, 24, 3, 1, 1), (23, 29, 16, 12, 3, 2, 1), (22, 30, 12, 20, 1, 1, 0), (21, 19, 12, 8, 1, 2, 0),
          (19, 21, 8, 8, 5, 1, 2), (20, 22, 8, 8, 5, 3, 2), (17, 15, 8, 8, 3, 1, 0), (32, 32, 1, 16, 7, 2, 3)]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_bf16_conv_is_the_float32_conv_of_bf16_operands(shape):
    h, w, ci, co, k, s, p = shape
    rng = np.random.default_rng(sum(shape))
    x = jnp.asarray(rng.standard_normal((2, h, w, ci)), jnp.float32)
    kern = jnp.asarray(rng.standard_normal((k, k, ci, co)) / (k * k * ci) ** 0.5, jnp.float32)
    hp = jax.lax.Precision.HIGHEST
    ref = _conv(x, kern, s, p, hp)
    out = jax.jit(conv2d_bf16, static_argnums=(2, 3))(x, kern, s, p)
    assert out.shape == ref.shape and out.dtype == jnp.float32
    scale = float(jnp.abs(ref).max())
    if ci < MIN_GEMM_CIN:  # the stem: an XLA convolution in float32 (XLA:CPU multiplies float32 exactly)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-5 * scale)
        return
    # bf16 operands, float32 sums: the float32 conv of the rounded operands up to summation order ...
    rounded = _conv(x.astype(jnp.bfloat16).astype(jnp.float32), kern.astype(jnp.bfloat16).astype(jnp.float32), s, p, hp)
    assert float(jnp.abs(out - rounded).max()) <= 2e-6 * scale
    # ... and the float32 conv within bf16 rounding (8-bit mantissas: 2^-9 relative per operand)
    err = float(jnp.abs(out - ref).max()) / scale
    assert 1e-4 < err < 1e-2, err


def test_bf16_conv_keeps_the_compute_dtype_and_differentiates():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((1, 12, 14, 8)), jnp.float32)
    kern = jnp.asarray(rng.standard_normal((3, 3, 8, 8)) / 8.0, jnp.float32)
    assert conv2d(x.astype(jnp.bfloat16), kern.astype(jnp.bfloat16), 1, 1, bf16_gemm=True).dtype == jnp.bfloat16
    assert conv2d(x, kern, 2, 1, bf16_gemm=False).dtype == jnp.float32

    def grads(f):
        return jax.jit(jax.grad(lambda x, k: (f(x, k) ** 2).sum(), argnums=(0, 1)))(x, kern)

    g = grads(lambda x, k: conv2d_bf16(x, k, 2, 1))
    g32 = grads(lambda x, k: _conv(x, k, 2, 1, jax.lax.Precision.HIGHEST))
    for a, b in zip(g, g32):
        assert float(jnp.abs(a - b).max() / jnp.abs(b).max()) < 2e-2


# --------------------------------------------------------------------------------------------
# the program
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _variables():
    """Abstract variables of the `small` preset (their shapes do not depend on the policy)."""
    from topicfm_jax.models.topicfm import TopicFM

    image = jax.ShapeDtypeStruct((1, 64, 96, 1), jnp.float32)
    return jax.eval_shape(lambda x: TopicFM(preset("small")).init(jax.random.PRNGKey(0), x, x), image)


def _lowered(**changes):
    """The backbone of the `small` preset (`TopicFM.features`) lowered for one 64x96 image (nothing computed)."""
    from topicfm_jax.models.topicfm import TopicFM

    cfg = preset("small").replace(**changes)
    fn = jax.jit(lambda v, x: TopicFM(cfg).apply(v, x, method=TopicFM.features))
    return fn.lower(_variables(), jax.ShapeDtypeStruct((1, 64, 96, 1), jnp.float32)).as_text()


def _ops(text, op):
    return re.findall(rf"stablehlo\.{op}\b.*", text)


def test_forcing_decides_the_backbone_program():
    on, off = _lowered(precision="fast", cpu_bf16=True), _lowered(precision="fast", cpu_bf16=False)
    exact = _lowered(cpu_bf16=None)
    # forced off: the old `fast` program, every conv of the FPN an XLA convolution (18)
    assert len(_ops(off, "convolution")) == len(_ops(exact, "convolution")) == 18
    assert not any("bf16" in op for op in _ops(off, "convolution"))
    # forced on: only the gray stem stays a convolution; the other 17 are bf16 x bf16 -> f32 dots: one per
    # stride-1 conv (11 3x3, 3 1x1), one per input phase of the 3 stride-2 ones (4 each)
    assert len(_ops(on, "convolution")) == 1
    bf16_dots = [op for op in _ops(on, "dot_general") if "bf16>" in op and "f32>" in op]
    assert len(bf16_dots) == 11 + 3 + 3 * 4 and not any("bf16" in op for op in _ops(off, "dot_general"))
    # under `exact` the flag changes nothing
    assert _lowered(cpu_bf16=True) == exact


# --------------------------------------------------------------------------------------------
# the flags
# --------------------------------------------------------------------------------------------

class _Stub:
    """What `with_precision` and `load_topicfm` need of a Matcher."""

    def __init__(self, policy="exact"):
        self.policy = policy
        self.cfg = argparse.Namespace(precision=policy)

    def with_precision(self, policy):
        return _Stub(policy)

    def with_resize(self, rule):
        return self


def test_match_cli_precision_flag(monkeypatch):
    from topicfm_jax.cli.common import UserError
    from topicfm_jax.cli.main import build_parser
    from topicfm_jax.cli.match import with_precision

    parse = build_parser().parse_args
    assert parse(["match", "a.png", "b.png", "--precision", "fast"]).precision == "fast"
    assert parse(["match", "a.png", "b.png"]).precision is None  # the model's own
    assert with_precision(_Stub(), parse(["match", "a", "b", "--precision", "fast"])).policy == "fast"
    # a namespace without precision (the one reconstruct / localize build today) keeps the model's policy
    stub = _Stub()
    assert with_precision(stub, argparse.Namespace()) is stub
    with pytest.raises(UserError, match="--precision must be one of exact, fast"):
        with_precision(stub, argparse.Namespace(precision="tf32"))
    with pytest.raises(SystemExit):
        parse(["match", "a.png", "b.png", "--precision", "tf32"])
    # a bad TOPICFM_CPU_BF16 is a user error as soon as `fast` is asked for (exact does not read it)
    monkeypatch.setenv(cpu_features.ENV, "maybe")
    with pytest.raises(UserError, match="TOPICFM_CPU_BF16='maybe'"):
        with_precision(stub, argparse.Namespace(precision="fast"))
    assert with_precision(stub, argparse.Namespace(precision="exact")).policy == "exact"


@pytest.mark.slow
def test_match_cli_runs_fast_and_says_so(tmp_path, capsys):
    import cv2
    from conftest import textured_scene as scene

    from topicfm_jax.cli.main import main

    big = scene(176, 208, 5)
    a, b, js = tmp_path / "a.png", tmp_path / "b.png", tmp_path / "m.json"
    cv2.imwrite(str(a), big[:128, :160])
    cv2.imwrite(str(b), big[40:168, 30:190])
    rc = main(["match", str(a), str(b), "--random-weights", "--preset", "small", "--threshold", "0", "--resize", "160",
               "--max-matches", "12", "--out", str(tmp_path / "m.png"), "--json", str(js), "--precision", "fast"])
    assert rc == 0, capsys.readouterr().err
    info = json.loads(js.read_text())
    assert info["precision"] == "fast" and info["cpu_bf16"] == cpu_features.cpu_bf16()


def test_eval_precision_flag(monkeypatch):
    from topicfm_jax.evaluation.methods import build_methods, load_topicfm
    from topicfm_jax.evaluation.runner import parse_args, run_settings
    from topicfm_jax.inference.matcher import Matcher

    args = parse_args(["--random-weights", "--methods", "topicfm", "--precision", "fast"])
    assert args.precision == "fast" and run_settings(args, ["x"])["precision"] == "fast"
    # runs written before the flag (and exact ones) keep their settings, so they continue
    assert "precision" not in run_settings(parse_args(["--random-weights", "--methods", "topicfm"]), ["x"])

    monkeypatch.setattr(Matcher, "random", staticmethod(lambda *a, **k: _Stub()))
    assert load_topicfm(random_preset="small", precision="fast").policy == "fast"
    assert load_topicfm(random_preset="small").policy == "exact"
    methods, about = build_methods("topicfm", random_preset="small", precision="fast")
    (label,) = methods
    assert label == "topicfm[RANDOM-small]" and about[label].endswith("precision fast")
