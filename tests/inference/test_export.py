"""jax.export round trip: the deserialised matcher (run in a fresh process without model code) gives
the output of the jitted matcher, padding masks included."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from topicfm_jax.inference.export import OUTPUT_KEYS, ExportError, export_matcher, load_exported
from topicfm_jax.inference.matcher import Matcher
from topicfm_jax.inference.network import compiled_network

ROOT = Path(__file__).resolve().parents[2]
SHAPE0, SHAPE1, BATCH = (128, 160), (112, 176), 2

RUNNER = """
import json, sys
import numpy as np
from topicfm_jax.inference.export import load_exported
run = load_exported(sys.argv[1])
inp = np.load(sys.argv[2])
out = run(inp["image0"], inp["image1"], inp["mask0"], inp["mask1"])
np.savez(sys.argv[3], **out)
heavy = sorted(m for m in sys.modules if m.startswith(("topicfm_jax.models", "topicfm_jax.inference.matcher",
                                                        "topicfm_jax.inference.network", "flax")))
print(json.dumps({"heavy": heavy, "batch": run.batch, "shape0": run.shape0, "shape1": run.shape1}))
"""


def inputs():
    rng = np.random.default_rng(0)
    im0 = rng.uniform(size=(BATCH, *SHAPE0)).astype(np.float32)
    im1 = rng.uniform(size=(BATCH, *SHAPE1)).astype(np.float32)
    m0 = np.ones((BATCH, SHAPE0[0] // 8, SHAPE0[1] // 8), bool)
    m1 = np.ones((BATCH, SHAPE1[0] // 8, SHAPE1[1] // 8), bool)
    im0[1, 96:], m0[1, 12:] = 0.0, False  # pair 1, image0: a 96x160 image padded to the bucket
    im1[1, :, 144:], m1[1, :, 18:] = 0.0, False  # pair 1, image1: 112x144 padded
    return dict(image0=im0, image1=im1, mask0=m0, mask1=m1)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    m = Matcher.random("small", threshold=0.0)
    path = tmp_path_factory.mktemp("export") / "small.jaxexp"
    path.write_bytes(export_matcher(m.variables, m.cfg, SHAPE0, SHAPE1, BATCH))
    return m, path


@pytest.mark.slow
def test_round_trip_in_a_process_without_model_code(exported, tmp_path):
    m, path = exported
    inp = inputs()
    np.savez(tmp_path / "in.npz", **inp)
    cmd = [sys.executable, "-c", RUNNER, str(path), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["heavy"] == [], f"loading the export imported model code: {info['heavy']}"
    assert (info["batch"], tuple(info["shape0"]), tuple(info["shape1"])) == (BATCH, SHAPE0, SHAPE1)

    got = dict(np.load(tmp_path / "out.npz"))
    exe, _ = compiled_network(m.cfg, m.variables, BATCH, SHAPE0, SHAPE1)
    want = exe(m.variables, inp["image0"], inp["image1"], inp["mask0"], inp["mask1"])
    assert sorted(got) == sorted(OUTPUT_KEYS)
    for k in OUTPUT_KEYS:
        w = np.asarray(getattr(want, k))
        assert got[k].shape == w.shape and got[k].dtype == w.dtype, k
        if np.issubdtype(w.dtype, np.floating):
            np.testing.assert_allclose(got[k], w, rtol=1e-4, atol=1e-5, err_msg=k)
        else:
            np.testing.assert_array_equal(got[k], w, err_msg=k)
    assert want.valid.sum() > 0
    assert np.all(got["topic_map0"][1, 12:] == np.asarray(want.topic_map0)[1, 12:])


def test_shape_and_file_errors(exported, tmp_path):
    _, path = exported
    run = load_exported(path)
    x0 = np.zeros((BATCH, *SHAPE0), np.float32)
    with pytest.raises(ExportError, match=r"image1 must be \(2, 112, 176\).*got \(2, 128, 160\)"):
        run(x0, x0)
    with pytest.raises(ExportError, match="not found"):
        load_exported(tmp_path / "missing.jaxexp")
    (tmp_path / "junk.jaxexp").write_bytes(b"not an export")
    with pytest.raises(ExportError, match="cannot deserialise"):
        load_exported(tmp_path / "junk.jaxexp")
