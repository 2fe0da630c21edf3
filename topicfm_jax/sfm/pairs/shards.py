"""Which share of the pairs this process matches when many processes (one per GPU or host) match one scene.

`--shard I/N` sets it by hand. `--shard auto` takes it from JAX's distributed runtime, joined as training
joins it (`parallel.init_distributed` with `--coordinator/--num-processes/--process-id`, or, under `srun`
with several tasks or Open MPI's `mpirun`, `jax.distributed.initialize()` with no arguments, which reads
the launcher's environment): the process index and count are `jax.process_index()`,
`jax.process_count()`. Else it takes them from a SLURM job array: SLURM_ARRAY_TASK_ID counted from
SLURM_ARRAY_TASK_MIN (which need not be 0) in steps of SLURM_ARRAY_TASK_STEP, of SLURM_ARRAY_TASK_COUNT
tasks. Both at once (an `srun` of several tasks in each array task): array task t, process p of P is
share t * P + p. Else it refuses, in one line.

Processes in one JAX runtime can wait for each other (`wait_for_all`, then `leave`); array tasks cannot.
"""

from __future__ import annotations

import dataclasses
import os

from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.pairs.lists import parse_shard

JAX_RUNTIME = "JAX's distributed runtime"
SLURM_ARRAY = "the SLURM job array"
NO_SOURCE = ("--shard auto found neither JAX's distributed runtime (launch with srun or mpirun, or pass "
             "--coordinator, --num-processes and --process-id) nor a SLURM job array (SLURM_ARRAY_TASK_ID); "
             "give --shard I/N")


@dataclasses.dataclass(frozen=True)
class Share:
    """The index-th of count shares. together: every share is a process of one JAX runtime (they can wait
    for each other and one can merge them); joined: this process is in JAX's runtime (`leave` it at the end)."""

    index: int
    count: int
    source: str
    together: bool = False
    joined: bool = False


def launcher(environ) -> str | None:
    """The launcher of several processes that `jax.distributed.initialize()` reads by itself, if any."""
    if int(environ.get("SLURM_NTASKS", "1") or 1) > 1 and all(
            k in environ for k in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID")):
        return "srun"
    if "OMPI_MCA_orte_hnp_uri" in environ and int(environ.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
        return "mpirun"
    return None


def slurm_array(environ) -> tuple[int, int] | None:
    """(index, count) of this task in a SLURM job array, None outside one. SfmInputError for an array that
    is not an even range (e.g. --array=1,4,9)."""
    if "SLURM_ARRAY_TASK_ID" not in environ:
        return None
    try:
        task = int(environ["SLURM_ARRAY_TASK_ID"])
        lo = int(environ.get("SLURM_ARRAY_TASK_MIN", 0))
        step = int(environ.get("SLURM_ARRAY_TASK_STEP", 1) or 1)
        count = int(environ["SLURM_ARRAY_TASK_COUNT"])
        hi = int(environ.get("SLURM_ARRAY_TASK_MAX", lo + step * (count - 1)))
    except (KeyError, ValueError):
        raise SfmInputError("--shard auto: SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT, _MIN, _MAX or "
                            "_STEP is missing or not a number; give --shard I/N") from None
    index, off = divmod(task - lo, step)
    if off or not 0 <= index < count or (hi - lo) // step + 1 != count:
        raise SfmInputError(f"--shard auto: the SLURM job array ({lo}-{hi}:{step}, {count} tasks, this one {task}) "
                            "is not an even range; submit it as --array=0-N (any start, any step) or give --shard I/N")
    return index, count


def join_jax(environ, coordinator=None, num_processes=None, process_id=None) -> tuple[int, int] | None:
    """Join JAX's distributed runtime when the flags or the launcher ask for it -> (process index, count);
    None when nothing does. Must run before anything touches a JAX device."""
    import jax

    flags = (coordinator, num_processes, process_id)
    if not jax.distributed.is_initialized():
        if any(v is not None for v in flags):
            from topicfm_jax.parallel import init_distributed

            try:
                init_distributed(coordinator, num_processes, process_id)
            except ValueError as e:
                raise SfmInputError(str(e)) from None
        elif launcher(environ):
            jax.config.update("jax_cpu_collectives_implementation", "gloo")  # the barrier, on CPU
            jax.distributed.initialize()
        else:
            return None
    return jax.process_index(), jax.process_count()


def resolve_shard(text: str, environ=None, coordinator=None, num_processes=None, process_id=None) -> Share:
    """'I/N' or 'auto' -> this process's `Share` (see the module doc)."""
    environ = os.environ if environ is None else environ
    flags = (coordinator, num_processes, process_id)
    if text != "auto":
        if any(v is not None for v in flags):
            raise SfmInputError("--coordinator, --num-processes and --process-id go with --shard auto")
        i, n = parse_shard(text)
        return Share(i, n, "--shard")
    array = slurm_array(environ)
    procs = join_jax(environ, *flags)
    if procs is not None and procs[1] > 1:
        p, np_ = procs
        if array is None:
            return Share(p, np_, JAX_RUNTIME, together=True, joined=True)
        t, nt = array
        return Share(t * np_ + p, nt * np_, f"{SLURM_ARRAY} and {JAX_RUNTIME}", joined=True)
    if array is not None:
        return Share(*array, SLURM_ARRAY, joined=procs is not None)
    raise SfmInputError(NO_SOURCE)


def wait_for_all(name: str) -> None:
    """Block until every process of JAX's runtime gets here (a tiny collective over all devices). What the
    collectives library prints on connecting (gloo, on CPU: a line on stdout) goes to stderr, so that stdout
    keeps the command's own result line only."""
    import sys

    from jax.experimental import multihost_utils

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        multihost_utils.sync_global_devices(name)
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def leave() -> None:
    """Leave JAX's distributed runtime (all processes together, after `wait_for_all`); this process's own
    devices stay usable."""
    import jax

    jax.distributed.shutdown()


__all__ = ["JAX_RUNTIME", "SLURM_ARRAY", "NO_SOURCE", "Share", "launcher", "slurm_array", "join_jax",
           "resolve_shard", "wait_for_all", "leave"]
