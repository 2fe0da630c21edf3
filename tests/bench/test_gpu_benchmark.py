"""benchmarks/gpu.py: the CPU smoke run of its inference section writes the JSON the GPU run will
(both precision policies, the work split, positive latencies), and its training batch search finds the
largest batch that fits (a stand-in `measure` that runs out of memory past a batch)."""

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_quick_inference_run_writes_json(tmp_path):
    out = tmp_path / "gpu.json"
    cmd = [sys.executable, "-m", "benchmarks.gpu", "--quick", "--sections", "inference",
           "--json", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    d = json.loads(out.read_text())
    assert d["env"]["device"].startswith("cpu") and d["env"]["execution"]["fine_chunk"] == 128
    rows = d["inference"]
    assert [(r["policy"], r["size"], r["batch"], r["fine"]) for r in rows] == [
        ("fast", "160x128", 1, "all"), ("exact", "160x128", 1, "all")]
    for r in rows:
        assert 0 < r["median_ms"] <= r["p90_ms"] and r["compile_s"] > 0 and r["buffer_slots"] == 20 * 16
    assert d["elapsed_s"] > 0 and "done in" in proc.stdout


@pytest.fixture
def gpu(monkeypatch):
    monkeypatch.setenv("TOPICFM_KEEP_HOST_MEMORY", "0")  # importing the script must not retune this process
    return importlib.import_module("benchmarks.gpu")


def test_train_batch_search(gpu, monkeypatch):
    from benchmarks import train_throughput

    calls = []

    def fake_measure(name, size, batch, steps, paths):
        calls.append(batch)
        if batch > 6:
            raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 123 bytes")
        return {paths[0]: dict(compile_s=1.0, step_s=0.1 * batch ** 0.5, pairs_per_s=batch / (0.1 * batch ** 0.5))}

    monkeypatch.setattr(train_throughput, "measure", fake_measure)
    r = gpu.train_search("lite", (480, 640), 2, 3, max_tries=6, budget=gpu.Budget(100), min_item_s=1)
    assert calls == [2, 4, 8, 6]  # doubled until a failure, then one try in between
    assert r["largest_batch"] == 6 and r["first_failed"] == 8 and r["stopped_by"] == "out of memory"
    assert r["tries"][2]["out_of_memory"] is True
    calls.clear()
    r = gpu.train_search("lite", (480, 640), 2, 3, max_tries=2, budget=gpu.Budget(100), min_item_s=1)
    assert calls == [2, 4] and r["largest_batch"] == 4 and r["stopped_by"] == "tries"
    calls.clear()
    r = gpu.train_search("lite", (480, 640), 2, 3, max_tries=6, budget=gpu.Budget(0), min_item_s=1)
    assert calls == [] and r["largest_batch"] is None and r["stopped_by"] == "budget"


def test_parity_fixture_default(gpu):
    f = gpu.default_parity_fixture()
    assert f is None or (f / "config.json").exists()
