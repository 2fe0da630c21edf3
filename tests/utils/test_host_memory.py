"""host_memory.keep_freed_memory: after it, large XLA:CPU outputs stop page-faulting on every call."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

PROBE = textwrap.dedent("""
    import json, resource, sys
    from topicfm_jax.utils.host_memory import keep_freed_memory
    applied = keep_freed_memory()
    import jax, jax.numpy as jnp
    f = jax.jit(lambda a: a * 2.0 + 1.0)
    x = jnp.ones((16 * 2**20,), jnp.float32)  # 64 MiB in, a fresh 64 MiB out per call
    for _ in range(6):  # the heap grows to its working size over the first calls
        f(x).block_until_ready()
    faults = []
    for _ in range(10):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        f(x).block_until_ready()
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(json.dumps({"applied": applied, "faults": faults}))
""")


def on_glibc() -> bool:
    try:
        return sys.platform.startswith("linux") and os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        return False


def probe(**env) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE], env={**os.environ, "JAX_PLATFORMS": "cpu", **env},
                         capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(not on_glibc(), reason="keep_freed_memory tunes glibc malloc (Linux/glibc only)")
def test_kept_memory_is_not_faulted_in_again():
    r = probe()
    assert r["applied"] is True
    pages = 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    # The freed 64 MiB output block is reused, not mapped and faulted in again. (Without the setting
    # every call faults all its pages in; with it a call now and then still extends the heap.)
    assert min(r["faults"]) < pages // 20, r


@pytest.mark.slow
def test_switch_off_by_environment():
    assert probe(TOPICFM_KEEP_HOST_MEMORY="0")["applied"] is False


DECIDE = textwrap.dedent("""
    import json, sys
    if sys.argv[1] == "jax-first":
        import jax  # imported (configured by the environment), no backend started
    from topicfm_jax.utils.host_memory import expected_platform, keep_freed_memory
    applied = keep_freed_memory()
    from jax._src import xla_bridge
    print(json.dumps({"applied": applied, "platform": expected_platform(), "started": bool(xla_bridge._backends)}))
""")


def decide(order: str, **env) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "TOPICFM_KEEP_HOST_MEMORY")}
    out = subprocess.run([sys.executable, "-c", DECIDE, order], env={**base, **env}, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(not on_glibc(), reason="keep_freed_memory tunes glibc malloc (Linux/glibc only)")
@pytest.mark.parametrize("order", ["jax-first", "host-memory-first"])
def test_applies_only_on_cpu_without_starting_a_backend(order):
    assert decide(order, JAX_PLATFORMS="cpu") == {"applied": True, "platform": "cpu", "started": False}
    # configured for a GPU (absent here): not applied, and no backend was started to find that out
    assert decide(order, JAX_PLATFORMS="cuda,cpu") == {"applied": False, "platform": "accelerator", "started": False}
    assert decide(order, JAX_PLATFORMS="cuda", TOPICFM_KEEP_HOST_MEMORY="1")["applied"] is True  # forced


def test_expected_platform_rules():
    from topicfm_jax.utils.host_memory import expected_platform

    none = dict(plugins=[], exists=lambda p: False)
    assert expected_platform({}, **none) == "cpu"
    assert expected_platform({"JAX_PLATFORMS": "cpu"}, plugins=["xla_cuda12"], exists=lambda p: True) == "cpu"
    assert expected_platform({"JAX_PLATFORMS": "tpu,cpu"}, **none) == "accelerator"
    assert expected_platform({"JAX_PLATFORM_NAME": "gpu"}, **none) == "accelerator"
    # nothing configured: a plugin counts when its device is there
    gpu_present = lambda p: p.startswith("/dev/nvidia")  # noqa: E731
    assert expected_platform({}, plugins=["xla_cuda12"], exists=gpu_present) == "accelerator"
    assert expected_platform({}, plugins=["xla_cuda12"], exists=lambda p: False) == "cpu"  # CUDA wheel, no GPU
    assert expected_platform({}, plugins=["libtpu"], exists=gpu_present) == "cpu"
    assert expected_platform({}, plugins=["libtpu"], exists=lambda p: p.startswith("/dev/accel")) == "accelerator"
    assert expected_platform({}, plugins=["some_new_chip"], exists=lambda p: False) == "accelerator"
