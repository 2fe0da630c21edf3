"""Multi-process training on one machine: JAX's distributed runtime, gloo CPU collectives, localhost.

train.py runs as 2 processes x 1 CPU device and as 1 process x 2 devices on the same global batch
(4 pairs): the first step's loss, gradient norm, parameters and BatchNorm statistics agree; a
2-process checkpoint resumes on 2 processes and on 1, and both equal the uninterrupted run.
Every process is killed in a `finally`; a shared compilation cache keeps the second phase short.
"""

import contextlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import load_train_py, xla_flags

from topicfm_jax.checkpoint import TrainCheckpoints, load_model
from topicfm_jax.data.loader import Loader

REPO = Path(__file__).resolve().parents[2]
COMMON = ["--preset", "small", "--size", "64x96", "--batch-size", "4", "--epoch-length", "16", "--workers", "1",
          "--val-pairs", "1", "--val-every", "1000", "--save-every", "1"]
PHASE_TIMEOUT = 420  # seconds per phase (both compile from scratch in the first)


class Src:
    def __len__(self):
        return 24

    def __getitem__(self, i):
        return {"x": np.full((1,), i, np.float32)}


def test_loader_position_remaps_to_other_process_counts():
    """The saved position counts global batches: any process count reads on with the same global rows."""
    with Loader(Src(), 4, seed=1, mesh=None, process_index=0, process_count=2) as ld:
        for _ in range(7):  # into the second epoch (6 steps per epoch)
            next(ld)
        pos = ld.state()
    with Loader(Src(), 4, seed=1, mesh=None) as whole:
        want = [next(whole)["index"] for _ in range(10)][7:]
    for n in (1, 2, 4):
        parts = []
        for p in range(n):
            with Loader(Src(), 4, seed=1, mesh=None, start=pos, process_index=p, process_count=n) as ld:
                parts.append([next(ld)["index"] for _ in range(3)])
        for s in range(3):
            np.testing.assert_array_equal(np.concatenate([parts[p][s] for p in range(n)]), want[s])


def test_distributed_flags_are_checked(tmp_path, capsys):
    train = load_train_py()

    argv = ["--steps", "1", "--ckpt-dir", str(tmp_path / "a")]
    assert train.main([*argv, "--num-processes", "2", "--coordinator", "127.0.0.1:1234"]) == 2
    assert "needs --process-id" in capsys.readouterr().err
    assert train.main([*argv, "--num-processes", "2", "--process-id", "2", "--coordinator", "localhost:1"]) == 2
    assert "must be in [0, --num-processes 2)" in capsys.readouterr().err


def test_processes_agree_on_a_stop_every_n_steps(monkeypatch):
    """Several processes: the all-gather runs at the multiples of `every` only, and is true on every process
    when any was signalled (the other process's flag stands in for the all-gather here); one process stops
    at the next step, with no all-gather."""
    from topicfm_jax.training import stop as stop_mod

    others = {"signalled": False}
    calls = []

    def any_process(flag):
        calls.append(flag)
        return flag or others["signalled"]

    monkeypatch.setattr(stop_mod, "any_process", any_process)
    with pytest.raises(ValueError, match="every: 0 is not a positive integer"):
        stop_mod.StopRequest(2, 0)
    req = stop_mod.StopRequest(2, 10)
    try:
        assert "up to the next multiple of 10" in req.what and req.what.startswith("the step in flight")
        assert not any(req.agreed(s) for s in range(0, 25)) and len(calls) == 3  # steps 0, 10 and 20
        req.requested = "SIGTERM"  # signalled at step 25: the processes stop together at step 30
        assert [s for s in range(25, 31) if req.agreed(s)] == [30] and calls[-1] is True
        req.requested, others["signalled"] = None, True  # another process was signalled
        assert not req.agreed(31) and req.agreed(40) and req.requested == "a signal to another process"
    finally:
        req.restore()
    one = stop_mod.StopRequest(1, 10)
    try:
        n = len(calls)
        one.requested = "SIGINT"
        assert one.agreed(3) and len(calls) == n and one.what == "the step in flight, then saving"
    finally:
        one.restore()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One compilation cache for the module: its train.py processes compile the same small step."""
    return tmp_path_factory.mktemp("jax_cache")


def start(tag: str, n_proc: int, devices: int, args: list[str], tmp: Path, procs: list,
          env_of: dict[int, dict] | None = None, cache: Path | None = None) -> list:
    """Launch train.py as `n_proc` processes with `devices` CPU devices each; logs to tmp/<tag>.<i>.log.
    `env_of[i]`: extra environment variables for process i; `cache`: the compilation cache folder
    (default tmp/jax_cache)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(f"--xla_force_host_platform_device_count={devices}"),
               PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]),
               JAX_COMPILATION_CACHE_DIR=str(cache or tmp / "jax_cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", OMP_NUM_THREADS="1")
    dist = ["--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", str(n_proc)] if n_proc > 1 else []
    group = []
    for i in range(n_proc):
        log = open(tmp / f"{tag}.{i}.log", "w")
        cmd = [sys.executable, str(REPO / "train.py"), *COMMON, *args, *dist]
        cmd += ["--process-id", str(i)] if n_proc > 1 else []
        p = subprocess.Popen(cmd, env={**env, **(env_of or {}).get(i, {})}, stdout=log, stderr=subprocess.STDOUT,
                             cwd=tmp, start_new_session=True)
        log.close()
        p.tag = f"{tag}.{i}"
        procs.append(p)
        group.append(p)
    return group


def wait(group: list, tmp: Path, timeout: float, rc: int = 0) -> None:
    """All processes of `group` exit with `rc` within `timeout`, or the test fails (at the first failure) with
    their logs."""
    deadline = time.monotonic() + timeout
    while any(p.poll() is None for p in group):
        if any(p.poll() not in (None, rc) for p in group) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    if all(p.poll() == rc for p in group):
        return
    logs = "\n".join(f"--- {p.tag} (rc {p.poll()}):\n" + (tmp / f"{p.tag}.log").read_text()[-3000:] for p in group)
    pytest.fail(f"train.py processes failed or timed out after {timeout:.0f} s\n{logs}")


@contextlib.contextmanager
def processes():
    procs: list = []
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=30)


def metrics(run: Path) -> dict[int, dict]:
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train_lines = [m for m in lines if "loss" in m]
    steps = [m["step"] for m in train_lines]
    assert len(steps) == len(set(steps)), f"a step logged twice (by more than one process?): {steps}"
    return {m["step"]: m for m in train_lines}


def flat(run: Path, step: int) -> tuple[np.ndarray, np.ndarray]:
    ck = TrainCheckpoints(run)
    v = ck.restore_variables(step)
    ck.close()
    return tuple(np.concatenate([np.ravel(x) for x in jax.tree.leaves(v[k])]) for k in ("params", "batch_stats"))


def assert_same_run(a: Path, b: Path, step: int, lr_sum: float) -> None:
    ma, mb = metrics(a)[step], metrics(b)[step]
    assert abs(ma["loss"] - mb["loss"]) <= 1e-4 * abs(mb["loss"]), (ma, mb)
    assert abs(ma["grad_norm"] - mb["grad_norm"]) <= 1e-4 * mb["grad_norm"], (ma, mb)
    (pa, ba), (pb, bb) = flat(a, step), flat(b, step)
    d = np.abs(pa - pb)
    # AdamW moves each weight by about lr * sign(grad) a step: a weight whose gradient is ~0 may move
    # differently under another summation order, so a tiny fraction may differ, none by more than 2 lr a step
    assert (d > 1e-6).mean() < 1e-3 and d.max() <= 2 * lr_sum, (float(d.max()), float((d > 1e-6).mean()))
    np.testing.assert_allclose(ba, bb, rtol=1e-4, atol=1e-5)  # BatchNorm statistics over the global batch


@pytest.mark.slow
def test_two_processes_match_one_process_and_resume(tmp_path, cache):
    t0 = time.monotonic()
    multi, single, other = tmp_path / "multi", tmp_path / "single", tmp_path / "other"
    with processes() as procs:
        # phase 1: 2 processes x 1 device, one step | 1 process x 2 devices, two steps straight
        m1 = start("m1", 2, 1, ["--steps", "1", "--ckpt-dir", str(multi)], tmp_path, procs, cache=cache)
        s = start("s", 1, 2, ["--steps", "2", "--ckpt-dir", str(single), "--no-progress"], tmp_path, procs, cache=cache)
        wait(m1 + s, tmp_path, PHASE_TIMEOUT)
        t1 = time.monotonic()
        shutil.copytree(multi, other)
        # phase 2: the 2-process checkpoint resumes on 2 processes, and (a copy) on 1 process x 2 devices
        m2 = start("m2", 2, 1, ["--steps", "2", "--ckpt-dir", str(multi), "--resume", "--export",
                                str(tmp_path / "export")], tmp_path, procs, cache=cache)
        x = start("x", 1, 2, ["--steps", "2", "--ckpt-dir", str(other), "--resume", "--no-progress"], tmp_path, procs,
                  cache=cache)
        wait(m2 + x, tmp_path, PHASE_TIMEOUT)
    print(f"phase 1 {t1 - t0:.0f} s, phase 2 {time.monotonic() - t1:.0f} s")

    log = {p.tag: (tmp_path / f"{p.tag}.log").read_text() for p in procs}
    # process 0 reports; process 1 prints no progress bar, no metrics, no validation
    bar = re.compile(r"\| \d+/\d+ \[")
    assert '"step": 1' in log["m1.0"] and bar.search(log["m1.0"]), log["m1.0"][-2000:]
    for tag in ("m1.1", "m2.1"):
        assert '"step"' not in log[tag] and not bar.search(log[tag]) and "precision" not in log[tag], log[tag][-2000:]
    assert "resumed from step 1" in log["m2.0"] and "resumed from step 1" not in log["m2.1"]
    assert "written by 2 processes, now 1" in log["x.0"], log["x.0"][-2000:]
    assert json.loads((multi / "config.json").read_text())["processes"] == 2
    assert sorted(metrics(multi)) == [1, 2] and sorted(metrics(single)) == [1, 2]
    assert (multi / "best").is_dir() and any("val_precision" in line for line in open(multi / "metrics.jsonl"))

    lr = metrics(single)
    lr1, lr2 = lr[1]["lr"], lr[1]["lr"] + lr[2]["lr"]
    assert_same_run(multi, single, 1, lr1)  # first step: 2 processes == 1 process, same global batch
    assert_same_run(multi, single, 2, lr2)  # resumed on 2 processes == uninterrupted
    assert_same_run(other, single, 2, lr2)  # resumed on 1 process (data position remapped) == uninterrupted
    # the export (written by both processes) holds the final weights
    _, var = load_model(tmp_path / "export")
    exported = np.concatenate([np.ravel(v) for v in jax.tree.leaves(var["params"])])
    np.testing.assert_array_equal(exported, flat(multi, 2)[0])


@pytest.mark.slow
def test_a_stop_on_one_process_stops_all_at_the_same_step(tmp_path, cache):
    """SIGTERM to process 1 alone, while its step 1 runs: both processes go on to the next stop check (step
    STOP_CHECK_EVERY), agree there, save one checkpoint together at that step and exit 130; it resumes on 2
    processes."""
    from topicfm_jax.training.loop import STOP_CHECK_EVERY

    at = STOP_CHECK_EVERY
    run = tmp_path / "run"
    args = ["--steps", "1000", "--save-every", "1000", "--val-pairs", "0", "--ckpt-dir", str(run)]
    with processes() as procs:
        g = start("stop", 2, 1, args, tmp_path, procs, env_of={1: {"TOPICFM_TEST_SIGNAL_AT": "1:TERM"}}, cache=cache)
        wait(g, tmp_path, PHASE_TIMEOUT, rc=130)
        log = {p.tag: (tmp_path / f"{p.tag}.log").read_text() for p in procs}
        assert "stopping after the step in flight" in log["stop.1"], log["stop.1"][-2000:]
        assert f"stopped at step {at}: saving" in log["stop.0"], log["stop.0"][-2000:]
        assert TrainCheckpoints(run).last.all_steps() == [at]
        r = start("resume", 2, 1, [*args, "--resume", "--steps", str(at + 1)], tmp_path, procs, cache=cache)
        wait(r, tmp_path, PHASE_TIMEOUT)
    assert f"resumed from step {at}" in (tmp_path / "resume.0.log").read_text()
    assert TrainCheckpoints(run).last.all_steps() == [at, at + 1]
