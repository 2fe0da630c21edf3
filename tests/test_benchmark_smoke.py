"""benchmarks/inference.py --quick on the small preset, in a subprocess: it runs, prints the tables and
writes a JSON whose numbers are sane (full match buffer, positive latencies, stage profile present)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_quick_runs(tmp_path):
    out = tmp_path / "bench.json"
    script = ROOT / "benchmarks" / "inference.py"
    cmd = [sys.executable, str(script), "--preset", "small", "--quick", "--json", str(out)]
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
