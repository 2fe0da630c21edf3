"""The convolution (topicfm_jax.models.conv): GEMM kernel gradients against the library's own, and
Eigen's convolutions (the CPU default, a compile option) against YNNPACK's (XLA's default)."""

import dataclasses
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax.config import preset
from topicfm_jax.data.synthetic import collate
from topicfm_jax.models.conv import Conv, conv2d, conv_shapes, kernel_grad_gemm, resolve_weight_grad
from topicfm_jax.training.step import create_state, loss_and_aux
from topicfm_jax.utils.conv_library import compiler_options, resolve_conv_library


def _grads(x, k, g, stride, pad, weight_grad, library="ynn"):
    """(value, dx, dk) of a conv jitted with `library`'s compile options."""
    f = lambda x, k: jnp.vdot(conv2d(x, k, stride, pad, weight_grad, library=library), g)
    opts = compiler_options(library)
    y = jax.jit(lambda x, k: conv2d(x, k, stride, pad, weight_grad, library=library), compiler_options=opts)(x, k)
    return (y, *jax.jit(jax.grad(f, argnums=(0, 1)), compiler_options=opts)(x, k))


def _rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


SHAPES = sorted({(hwc, k, s, co) for name in ("lite", "outdoor")
                 for _, hwc, k, s, co in conv_shapes(preset(name).backbone.initial_dim,
                                                     preset(name).backbone.block_dims, (64, 96))})


@pytest.mark.slow
@pytest.mark.parametrize("hwc,k,s,co", SHAPES, ids=[f"{h}x{w}x{c}-k{k}s{s}-{co}" for (h, w, c), k, s, co in SHAPES])
def test_gradients_equal_xla_on_every_backbone_conv(hwc, k, s, co):
    """Every conv shape of the lite and outdoor backbones (at 64x96, batch 2 x 2 images), with
    YNNPACK's and Eigen's convolutions and either kernel gradient: value, input gradient and kernel
    gradient within 1e-5 relative of XLA's defaults (YNNPACK, its own kernel gradient)."""
    r = np.random.default_rng(k * 1000 + co)
    x = jnp.asarray(r.standard_normal((4, *hwc)), jnp.float32)
    kern = jnp.asarray(r.standard_normal((k, k, hwc[2], co)) / np.sqrt(k * k * hwc[2]), jnp.float32)
    y = conv2d(x, kern, s, k // 2, "xla")
    np.testing.assert_array_equal(np.asarray(conv2d(x, kern, s, k // 2, "gemm")), np.asarray(y))
    g = jnp.asarray(r.standard_normal(y.shape), jnp.float32)
    y0, dx0, dk0 = _grads(x, kern, g, s, k // 2, "xla")
    for wg, lib in (("gemm", "ynn"), ("xla", "eigen"), ("gemm", "eigen")):
        y1, dx1, dk1 = _grads(x, kern, g, s, k // 2, wg, lib)
        assert _rel(y1, y0) < 1e-5, (wg, lib)
        assert _rel(dk1, dk0) < 1e-5, (wg, lib)
        assert _rel(dx1, dx0) < 1e-5, (wg, lib)


def test_conv_library_by_backend_and_its_compile_option():
    """None is Eigen on CPU and nothing elsewhere; on CPU the option takes the convolutions (and
    nothing else) away from YNNPACK in the compiled program, and YNNPACK is what XLA does without it."""
    assert resolve_conv_library(None, "cpu") == "eigen" and resolve_conv_library("ynn", "cpu") == "ynn"
    assert resolve_conv_library(None, "gpu") is None and resolve_conv_library("eigen", "gpu") is None
    assert compiler_options("ynn", "cpu") is None and compiler_options(None, "gpu") is None
    assert compiler_options(None, "cpu") == compiler_options("eigen", "cpu") is not None
    with pytest.raises(ValueError, match="conv_library"):
        resolve_conv_library("mkl")
    if jax.default_backend() != "cpu":
        return
    x, kern, w = jnp.ones((1, 32, 32, 32)), jnp.ones((3, 3, 32, 64)), jnp.ones((64, 8))

    def ynn_bodies(opts):
        """The bodies of the compiled program's YNNPACK fusions."""
        f = lambda x, k: conv2d(x, k, 1, 1, "xla").reshape(-1, 64) @ w
        text = jax.jit(f, compiler_options=opts).lower(x, kern).compile().as_text()
        called = [re.search(r"calls=%([\w.\-]+)", line).group(1) for line in text.splitlines()
                  if "__ynn_fusion" in line]
        return [re.search(r"^%" + re.escape(c) + r" .*?^}", text, re.M | re.S).group(0) for c in called]

    plain, eigen = ynn_bodies(None), ynn_bodies(compiler_options(None))
    assert any(" convolution(" in b for b in plain)  # XLA's default: YNNPACK runs the convolution
    assert not any(" convolution(" in b for b in eigen)  # with the option it does not
    assert any(" dot(" in b for b in plain) and any(" dot(" in b for b in eigen)  # the products stay with it


def test_kernel_grad_gemm_is_the_tap_formula():
    """dK[i, j, c, o] = sum over b, y, x of xpad[b, s*y + i, s*x + j, c] * g[b, y, x, o] (float64)."""
    r = np.random.default_rng(0)
    x, g = r.standard_normal((2, 9, 7, 3)), r.standard_normal((2, 5, 4, 2))  # 3x3, stride 2, pad 1
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    want = np.zeros((3, 3, 3, 2))
    for i in range(3):
        for j in range(3):
            want[i, j] = np.einsum("byxc,byxo->co", xp[:, i:i + 9:2, j:j + 7:2], g)
    got = kernel_grad_gemm(jnp.asarray(x, jnp.float32), jnp.asarray(g, jnp.float32), (3, 3), 2, 1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_conv_module_has_nn_conv_parameters():
    """Same parameter name, shape and initial values as nn.Conv (checkpoints unchanged)."""
    x = jnp.ones((1, 16, 16, 5))
    key = jax.random.PRNGKey(3)
    ours = Conv(7, 3, 2).init(key, x)
    theirs = nn.Conv(7, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)), use_bias=False).init(key, x)
    assert jax.tree.structure(ours) == jax.tree.structure(theirs)
    np.testing.assert_array_equal(np.asarray(ours["params"]["kernel"]), np.asarray(theirs["params"]["kernel"]))
    np.testing.assert_array_equal(np.asarray(Conv(7, 3, 2).apply(ours, x)),
                                  np.asarray(nn.Conv(7, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)),
                                                     use_bias=False).apply(theirs, x)))


def test_weight_grad_by_backend_library_and_shape():
    cpu = jax.default_backend() == "cpu"
    gemm_on_cpu = "gemm" if cpu else "xla"
    # Eigen (the CPU default): GEMMs for the 1x1 convs and the stem only
    assert resolve_weight_grad(None, 1, 1, 64, 96) == gemm_on_cpu
    assert resolve_weight_grad(None, 7, 2, 1, 64) == gemm_on_cpu
    assert resolve_weight_grad(None, 3, 1, 128, 128) == "xla"
    assert resolve_weight_grad(None, 3, 2, 64, 96) == "xla"
    # YNNPACK: also the strided and the wide 3x3 convs
    assert resolve_weight_grad(None, 3, 1, 128, 128, "ynn") == gemm_on_cpu
    assert resolve_weight_grad(None, 3, 2, 64, 96, "ynn") == gemm_on_cpu
    assert resolve_weight_grad(None, 3, 1, 64, 64, "ynn") == "xla"  # skinny tap products: XLA's is faster
    assert resolve_weight_grad("gemm", 3, 1, 64, 64) == "gemm"
    assert resolve_weight_grad("xla") == "xla"
    with pytest.raises(ValueError, match="weight_grad"):
        resolve_weight_grad("fft")


@pytest.mark.slow
def test_whole_model_gradients_agree_between_paths():
    """The small model's loss gradient (training mode, BatchNorm, TopicFormer, fine stage) with the
    GEMM kernel gradients equals the one with XLA's within float32 noise."""
    from topicfm_jax.config import TrainConfig
    from topicfm_jax.data.sources import make_source

    base = preset("small")
    src = make_source("synthetic", size=(64, 96), seed=0, length=2)
    batch = {k: jnp.asarray(v) for k, v in collate([src[0], src[1]]).items()}
    grads = {}
    for wg in ("xla", "gemm"):
        cfg = base.replace(backbone=dataclasses.replace(base.backbone, conv_weight_grad=wg))
        st = create_state(cfg, TrainConfig(batch_size=2))
        f = jax.jit(jax.grad(lambda p, bs=st.batch_stats, cfg=cfg: loss_and_aux(p, bs, batch, jax.random.PRNGKey(0),
                                                                                cfg)[0]))
        grads[wg] = f(st.params)
    flat0 = jax.tree_util.tree_flatten_with_path(grads["xla"])[0]
    flat1 = dict(jax.tree_util.tree_flatten_with_path(grads["gemm"])[0])
    scale = max(float(np.abs(np.asarray(v)).max()) for _, v in flat0)
    worst = max(float(np.abs(np.asarray(flat1[k]) - np.asarray(v)).max()) for k, v in flat0)
    assert worst / scale < 1e-4, worst / scale
