"""Training throughput (pairs/s) of the jitted train step, per preset, on whatever devices JAX sees.

    python benchmarks/train_throughput.py --presets small,lite,outdoor --size 240x320 --batch 2 --steps 5

Prints a table and writes JSON (--json). Compile time is reported separately; the steady-state rate
is the median over --steps timed steps on a fixed synthetic batch.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from topicfm_jax.config import TrainConfig, preset
from topicfm_jax.data.sources import make_source
from topicfm_jax.host_memory import keep_freed_memory
from topicfm_jax.parallel import make_mesh, shard_batch
from topicfm_jax.training import create_state, jit_train_step, replicate_state


def measure(name: str, size, batch: int, steps: int) -> dict:
    cfg, tc = preset(name), TrainConfig(batch_size=batch, lr=1e-3, warmup_steps=1)
    src = make_source("synthetic", size=size, seed=0, length=batch)
    host = {k: np.stack([src[i][k] for i in range(batch)]) for k in src[0]}
    mesh = make_mesh()
    step = jit_train_step(cfg, tc, mesh)
    state = replicate_state(create_state(cfg, tc), mesh)
    b = shard_batch(host, mesh)
    t = time.perf_counter()
    state, m = step(state, b)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, m = step(state, b)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    return {"preset": name, "size": list(size), "batch": batch, "devices": mesh.size, "compile_s": compile_s,
            "step_s": med, "pairs_per_s": batch / med, "platform": jax.devices()[0].platform}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="small,lite,outdoor")
    p.add_argument("--size", default="240x320")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--json")
    a = p.parse_args(argv)
    keep_freed_memory()  # before the first JAX computation, as train.py
    size = tuple(int(x) for x in a.size.lower().split("x"))
    rows = [measure(n, size, a.batch, a.steps) for n in a.presets.split(",")]
    print(f"{'preset':<9} {'size':>9} {'batch':>5} {'compile s':>9} {'step s':>7} {'pairs/s':>8}")
    for r in rows:
        print(f"{r['preset']:<9} {a.size:>9} {r['batch']:>5} {r['compile_s']:>9.1f} {r['step_s']:>7.2f} "
              f"{r['pairs_per_s']:>8.2f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
