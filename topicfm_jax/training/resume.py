"""Resuming a run: restore the newest checkpoint that restores, moving damaged newer ones aside."""

from __future__ import annotations

import time


def restore_newest_intact(ckpts, state):
    """(state, extra, damaged) from the newest step of `ckpts` that restores. The newer steps that did
    not are moved out of the way into `<ckpt-dir>/damaged/` (so the run can save those steps again),
    listed in `damaged` as (step, reason, new place). When none restores (damage everywhere, or a
    checkpoint of another model), nothing is moved and the CheckpointError gives every step's reason."""
    import shutil

    import jax

    from topicfm_jax.checkpoint import CheckpointError, sync_processes

    failed = []
    for step in sorted(ckpts.last.all_steps(), reverse=True):
        try:
            state, extra = ckpts.restore(state, step)
        except Exception as e:  # noqa: BLE001 - a damaged step: missing or truncated files, bad metadata
            failed.append((step, f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"))
            continue
        damaged = []
        if jax.process_index() == 0:
            for bad, why in failed:
                dest = ckpts.path / "damaged" / f"last_{bad}_{int(time.time())}"
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(ckpts.path / "last" / str(bad)), str(dest))
                damaged.append((bad, why, dest))
        if failed:
            sync_processes("moved damaged checkpoints")
            ckpts.last.reload()
        return state, extra, damaged
    raise CheckpointError(f"no checkpoint in {ckpts.path / 'last'} restores: "
                          + "; ".join(f"step {k}: {why}" for k, why in failed))
