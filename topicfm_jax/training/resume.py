"""Resuming a run: restore the newest checkpoint that restores, moving damaged newer ones aside."""

from __future__ import annotations

import dataclasses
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


def same_model(old, new) -> bool:
    """Whether weights trained under ModelConfig `old` go on under `new`: the same config, but for
    `loss.balance`, a choice of the run (like the schedule) that the weights do not depend on."""
    return old.replace(loss=dataclasses.replace(old.loss, balance=new.loss.balance)) == new


def check_resumable(old_meta: dict | None, model_cfg, train_cfg, run, workdir) -> None:
    """SetupError unless a run folder whose config.json is `old_meta` (None: none written) can go on
    with these settings: the same model config (but for `loss.balance`, a choice of the run like the
    schedule), the same global batch (the data position counts global batches), and a fine-stage
    learning-rate scale on the same side of 1 (the optimiser state's layout). Anything else may
    change between sessions."""
    from topicfm_jax.config import ModelConfig
    from topicfm_jax.training.run_config import SetupError

    if old_meta is not None and not same_model(ModelConfig.from_dict(old_meta["model"]), model_cfg):
        raise SetupError(f"{workdir} holds a different model config than --preset {run.preset}; "
                         "use another --ckpt-dir or the same preset")
    old_batch = (old_meta or {}).get("train", {}).get("batch_size", train_cfg.batch_size)
    if old_batch != train_cfg.batch_size:
        raise SetupError(f"{workdir} was trained with --batch-size {old_batch} (global); resume "
                         "with the same global batch size (the data position counts global batches)")
    old_scale = (old_meta or {}).get("train", {}).get("fine_lr_scale", 1.0)
    if (old_scale == 1.0) != (train_cfg.fine_lr_scale == 1.0):
        raise SetupError(f"{workdir} was trained with --fine-lr-scale {old_scale:g}, whose optimiser state "
                         f"{'has no' if old_scale == 1.0 else 'has a'} fine-stage entry; resume it with a scale "
                         f"{'of 1' if old_scale == 1.0 else 'other than 1'}, or start a new --ckpt-dir with "
                         f"--init {workdir} for --fine-lr-scale {train_cfg.fine_lr_scale:g}")
