"""`--shard auto`: the process index and count from JAX's distributed runtime (2 local processes, joined by
flags as train.py's, and by an emulated `srun` that JAX reads by itself), else from a SLURM job array
(its first task id need not be 0), else one line of refusal."""

import contextlib
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import require_pycolmap, xla_flags
from sfm_raw_matches import cli_settings
from sfm_scene import make_scene

from topicfm_jax.cli.main import main as cli
from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.matching.store import MatchStore, shard_path
from topicfm_jax.sfm.pairs.lists import exhaustive_pairs, shard_pairs
from topicfm_jax.sfm.pairs.order import cache_order
from topicfm_jax.sfm.pairs.shards import JAX_RUNTIME, NO_SOURCE, SLURM_ARRAY, Share, launcher, resolve_shard

ROOT = Path(__file__).resolve().parents[2]
LAUNCH_VARS = ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_MAX", "SLURM_ARRAY_TASK_STEP",
               "SLURM_ARRAY_TASK_COUNT", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID", "SLURM_JOB_ID",
               "SLURM_STEP_NODELIST", "OMPI_MCA_orte_hnp_uri", "OMPI_COMM_WORLD_SIZE", "JAX_COORDINATOR_ADDRESS")


def array(task, lo, hi, count, step=None):
    env = {"SLURM_ARRAY_TASK_ID": str(task), "SLURM_ARRAY_TASK_MIN": str(lo), "SLURM_ARRAY_TASK_MAX": str(hi),
           "SLURM_ARRAY_TASK_COUNT": str(count), "SLURM_JOB_ID": "4242"}
    if step is not None:
        env["SLURM_ARRAY_TASK_STEP"] = str(step)
    return env


def test_a_slurm_array_gives_the_share_counted_from_its_first_task():
    assert resolve_shard("auto", array(7, 5, 8, 4)) == Share(2, 4, SLURM_ARRAY)  # --array=5-8
    assert resolve_shard("auto", array(5, 5, 8, 4)) == Share(0, 4, SLURM_ARRAY)
    assert resolve_shard("auto", array(7, 1, 9, 5, step=2)) == Share(3, 5, SLURM_ARRAY)  # --array=1-9:2
    assert resolve_shard("auto", array(0, 0, 0, 1)) == Share(0, 1, SLURM_ARRAY)
    for bad in (array(4, 1, 9, 3), array(6, 1, 9, 5, step=2)):  # --array=1,4,9; an id off the step
        with pytest.raises(SfmInputError, match=r"--shard auto: the SLURM job array .* is not an even range"):
            resolve_shard("auto", bad)
    with pytest.raises(SfmInputError, match="SLURM_ARRAY_TASK_COUNT"):
        resolve_shard("auto", {"SLURM_ARRAY_TASK_ID": "3"})


def test_auto_without_a_runtime_or_an_array_refuses_and_i_of_n_is_by_hand():
    with pytest.raises(SfmInputError) as e:
        resolve_shard("auto", {})
    assert str(e.value) == NO_SOURCE and "\n" not in NO_SOURCE
    assert resolve_shard("1/3", {}) == Share(1, 3, "--shard")
    assert resolve_shard("1/3", array(7, 5, 8, 4)).source == "--shard"  # a hand-set share wins
    with pytest.raises(SfmInputError, match="go with --shard auto"):
        resolve_shard("1/3", {}, num_processes=2)


def test_the_launchers_jax_reads_by_itself():
    srun = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "node[01-02]", "SLURM_NTASKS": "8", "SLURM_PROCID": "3",
            "SLURM_LOCALID": "1"}
    assert launcher(srun) == "srun"
    assert launcher({**srun, "SLURM_NTASKS": "1"}) is None  # a batch step of one task (an array task, say)
    assert launcher({"OMPI_MCA_orte_hnp_uri": "1.0;tcp://10.0.0.1:4", "OMPI_COMM_WORLD_SIZE": "4"}) == "mpirun"
    assert launcher({}) is None


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    require_pycolmap()
    return make_scene(tmp_path_factory.mktemp("scene"), n=4)


@pytest.fixture
def no_launcher(monkeypatch):
    for k in LAUNCH_VARS:
        monkeypatch.delenv(k, raising=False)
    return monkeypatch


def test_match_pairs_auto_in_a_slurm_array_task_and_the_refusals(scene, tmp_path, no_launcher, capsys):
    out = tmp_path / "out"
    argv = ["match-pairs", str(scene["images"]), str(out), "--shard", "auto", "--no-progress"]
    code = cli(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"topicfm-jax match-pairs: error: {NO_SOURCE}"]
    # task 11 of --array=10-11: shard 1 of 2; its pairs are already in its file, so nothing is matched again
    mine = shard_pairs(cache_order(exhaustive_pairs(scene["names"]), 5), 1, 2)
    with MatchStore(shard_path(out, 1, 2), cli_settings(argv)) as store:
        for a, b in mine:
            store.write(a, b, [[1.0, 2.0]], [[3.0, 4.0]], [0.5])
    for k, v in array(11, 10, 11, 2).items():
        no_launcher.setenv(k, v)
    assert cli(argv) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"shard 1/2 (from {SLURM_ARRAY}): 0 pairs matched, {len(mine)} already done, "), line
    assert line.endswith(str(shard_path(out, 1, 2))) and not shard_path(out, 0, 2).exists()
    code = cli(["reconstruct", str(scene["images"]), str(out), "--shard", "auto", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "reconstruct --shard needs every share in one JAX runtime" in err[0]
    assert f"with {SLURM_ARRAY}, run match-pairs --shard, then merge-shards and reconstruct" in err[0]
    q = tmp_path / "q.txt"
    code = cli(["localize", str(scene["gt"]), str(scene["images"]), str(q), str(tmp_path / "p.txt"), "--shard",
                "auto", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "localize --shard needs every share in one JAX runtime" in err[0]
    assert "merge-shards WORK and localize with --work WORK" in err[0] and not (tmp_path / "p.txt").exists()


# ----------------------------------------------------------------------------- 2 processes, JAX's runtime


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_two(cmd_of, env_of, tmp_path, timeout=600):
    """Start 2 processes (cmd_of(i), env_of(i)) and wait for both: -> [(returncode, stdout, stderr)]."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k not in LAUNCH_VARS}
    base.update(JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(), OMP_NUM_THREADS="1",
                PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                JAX_COMPILATION_CACHE_DIR=os.environ.get("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "cache")))
    procs = []
    try:
        for i in range(2):
            procs.append(subprocess.Popen(cmd_of(i), env={**base, **env_of(i)}, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True, cwd=tmp_path))
        outs = [p.communicate(timeout=timeout) for p in procs]
        return [(p.returncode, *o) for p, o in zip(procs, outs)]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=30)


def done_pairs(path):
    with MatchStore(path, {}, mode="r") as st:
        return {frozenset(p) for p in st.pairs()}


@pytest.mark.slow
def test_match_pairs_auto_in_two_processes_joined_by_flags(scene, tmp_path):
    out, port = tmp_path / "out", free_port()

    def cmd(i):
        return [sys.executable, "-m", "topicfm_jax.cli", "match-pairs", str(scene["images"]), str(out), "--shard",
                "auto", "--resize", "192", "--no-progress", "--coordinator", f"127.0.0.1:{port}",
                "--num-processes", "2", "--process-id", str(i)]

    res = run_two(cmd, lambda i: {}, tmp_path)
    assert [r[0] for r in res] == [0, 0], [r[2][-3000:] for r in res]
    assert [len(o.strip().splitlines()) for _, o, _ in res] == [1, 1]  # stdout: the result line only
    lines = [o.strip() for _, o, _ in res]
    assert lines[0].startswith(f"shard 0/2 (from {JAX_RUNTIME}): ") and "all 2 shards done, 6 pairs merged" in lines[0]
    assert lines[1].startswith(f"shard 1/2 (from {JAX_RUNTIME}): ") and "process 0 merges the shards" in lines[1]
    a, b = done_pairs(shard_path(out, 0, 2)), done_pairs(shard_path(out, 1, 2))
    assert a and b and not a & b and a | b == {frozenset(p) for p in exhaustive_pairs(scene["names"])}
    assert done_pairs(out / "raw_matches.h5") == a | b


@pytest.mark.slow
def test_reconstruct_auto_in_two_processes_of_an_srun_step(scene, tmp_path):
    """No index anywhere on the command line: JAX reads SLURM's variables (as under `srun -n 2`)."""
    out, port = tmp_path / "out", free_port()

    def cmd(i):
        return [sys.executable, "-m", "topicfm_jax.cli", "reconstruct", str(scene["images"]), str(out), "--shard",
                "auto", "--resize", "192", "--no-progress", "--camera-mode", "single"]

    def env(i):
        return {"SLURM_JOB_ID": "4242", "SLURM_STEP_NODELIST": "127.0.0.1", "SLURM_NTASKS": "2",
                "SLURM_PROCID": str(i), "SLURM_LOCALID": str(i), "JAX_COORDINATOR_PORT": str(port)}

    (r0, o0, e0), (r1, o1, e1) = run_two(cmd, env, tmp_path)
    assert r0 == 0 and r1 == 0, (e0[-3000:], e1[-3000:])
    assert len(o1.strip().splitlines()) == 1 and "process 0 merges the shards and builds the model" in o1
    assert "all 2 shards done, 6 pairs merged" in e0
    assert len(o0.strip().splitlines()) == 1 and o0.startswith("4/4 images registered"), o0
    assert done_pairs(out / "raw_matches.h5") == {frozenset(p) for p in exhaustive_pairs(scene["names"])}
    assert (out / "model").is_dir()

    # localize --shard auto against that model, joined by flags: each process matches its share of the query
    # pairs into the work folder, process 0 merges them and localizes
    images = tmp_path / "images"
    images.mkdir()
    for n in scene["names"]:
        (images / n).write_bytes((scene["images"] / n).read_bytes())
    (images / "query.png").write_bytes((scene["images"] / scene["names"][2]).read_bytes())
    K, (h, w) = scene["K"], scene["hw"]
    queries = tmp_path / "queries.txt"
    queries.write_text(f"query.png PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}\n")
    poses, work, port = tmp_path / "poses.txt", tmp_path / "poses_work", free_port()

    def loc(i):
        return [sys.executable, "-m", "topicfm_jax.cli", "localize", str(out / "model"), str(images), str(queries),
                str(poses), "--shard", "auto", "--resize", "192", "--no-progress", "--coordinator",
                f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)]

    (r0, o0, e0), (r1, o1, e1) = run_two(loc, lambda i: {}, tmp_path)
    assert r0 == 0 and r1 == 0, (e0[-3000:], e1[-3000:])
    assert len(o1.strip().splitlines()) == 1 and "process 0 merges the shards and localizes the queries" in o1
    assert "all 2 shards done, 4 pairs merged" in e0 and o0.startswith("1/1 queries localized"), (o0, e0[-2000:])
    a, b = done_pairs(shard_path(work, 0, 2)), done_pairs(shard_path(work, 1, 2))
    assert a and b and not a & b and a | b == done_pairs(work / "raw_matches.h5")
    assert done_pairs(work / "raw_matches.h5") == {frozenset((n, "query.png")) for n in scene["names"]}
    assert poses.read_text().split()[0] == "query.png"
