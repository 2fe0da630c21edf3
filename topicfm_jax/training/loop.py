"""The training loop: `train(model_cfg, train_cfg, run_cfg, workdir) -> exit code`, built of small steps.

    from topicfm_jax.config import TrainConfig, preset
    from topicfm_jax.training.loop import train
    from topicfm_jax.training.run_config import RunConfig
    rc = train(preset("small"), TrainConfig(image_hw=(64, 96)), RunConfig(steps=2, val_pairs=0), "runs/x")

Reads top to bottom as `train` does: data -> mesh -> run folder (checkpoints, config.json) ->
state (fresh, from --init weights, or restored) -> jitted sharded step -> steps with the progress
bar, JSONL metrics, periodic held-out validation and checkpoints -> export and report. Each stage
is a function of its own that tests call directly.

Exit codes (train.py returns them): 0 done; 130 stopped by a signal (saved at the step reached) or
aborted by a second one (not saved); 1 an unexpected error in the loop (saved when one process can).
Settings or inputs that stop the run before it trains raise `SetupError` (train.py: one line, 2).

Messages go through the stdlib logger `topicfm_jax.training.loop` (`logger`): progress and results at INFO,
warnings and errors at WARNING / ERROR, each message a line as train.py prints it (train.py shows INFO on
stdout and the rest on stderr). A library user silences them with
`logging.getLogger("topicfm_jax.training").setLevel(logging.WARNING)` (or ERROR), or routes them with a
handler of their own; with no logging set up, Python shows only the warnings and errors. The progress bar
is tqdm's (`RunConfig.progress`), and the metrics go to metrics.jsonl whatever the logging.

Several processes (after `parallel.init_distributed`): process 0 logs, shows the progress bar and
writes config.json / metrics.jsonl; every process validates its own copy of the weights (the same
numbers everywhere, so all take the same checkpoint decisions) and takes part in every save,
restore and export; a stop signalled to any process stops all at the same step (they agree every
`STOP_CHECK_EVERY` steps, see `stop.StopRequest`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from topicfm_jax.checkpoint import CheckpointError, OutputExistsError, TrainCheckpoints, check_output_dir, load_model
from topicfm_jax.config import ModelConfig, TrainConfig
from topicfm_jax.parallel import local_replica, make_mesh, replicate, shard_batch
from topicfm_jax.training.resume import check_resumable, restore_newest_intact, same_model
from topicfm_jax.training.run_config import RUN_KEY, RunConfig, SetupError
from topicfm_jax.training.step import create_state, jit_train_step, variables_of
from topicfm_jax.training.stop import StopRequest, test_fail_hook, test_signal_hook
from topicfm_jax.training.validation import held_out_scores

logger = logging.getLogger(__name__)

PROG = "train.py"  # the name the run's messages go under
METRICS_FILE = "metrics.jsonl"
BEST_METRIC = "val_score"  # best/ keeps the checkpoint that scores highest: held-out AUC@5, else precision
LOG_EVERY = 10  # training metrics are logged every LOG_EVERY steps, at the first step and at the last
# Several processes agree on a stop every STOP_CHECK_EVERY steps (one all-gather each time, instead of one a
# step): at the steps where the host already waits for the logged metrics, so the all-gather never holds back
# a step that could have been dispatched; a stop then waits at most STOP_CHECK_EVERY - 1 steps. One process
# stops at the next step whatever it is.
STOP_CHECK_EVERY = LOG_EVERY


@dataclasses.dataclass
class Data:
    source: Any  # a data.sources.TrainSource
    train_idx: np.ndarray  # the source indices the loader reads
    val_idx: np.ndarray  # the held-out indices (empty: no validation)


@dataclasses.dataclass
class Progress:
    """Where the loop is: what the error and stop paths save, and what the run reports at the end."""

    state: Any
    step: int
    metrics: dict = dataclasses.field(default_factory=dict)  # the last logged training metrics


@functools.lru_cache(maxsize=4)
def compiled_step(model_cfg: ModelConfig, train_cfg: TrainConfig, mesh):
    """`step.jit_train_step`, one per (configs, mesh) in this process: a second run in the same
    process (a test, a notebook) reuses the compiled step."""
    return jit_train_step(model_cfg, train_cfg, mesh)


def check_export_target(run: RunConfig) -> None:
    """Before any training: the export at the end must not fail on its folder."""
    if run.export:
        try:
            check_output_dir(run.export, run.force, "--force")
        except OutputExistsError as e:
            raise SetupError(f"--export: {e}") from None


def build_data(train_cfg: TrainConfig, run: RunConfig) -> Data:
    """The training source and its split into training and held-out indices."""
    from topicfm_jax.data.loader import held_out, training_indices
    from topicfm_jax.data.sources import make_source

    try:
        source = make_source(run.data, run.source_dir(), run.index, train_cfg.image_hw, train_cfg.seed,
                             run.intrinsics, run.epoch_length, run.geometry(), run.photometric_config())
    except (FileNotFoundError, ValueError) as e:
        raise SetupError(str(e)) from None
    val_idx = held_out(source, run.val_pairs) if run.val_pairs else np.zeros(0, np.int64)
    return Data(source, training_indices(source, val_idx), val_idx)


def check_batch(train_cfg: TrainConfig, mesh) -> None:
    if train_cfg.batch_size % mesh.size:
        raise SetupError(f"--batch-size {train_cfg.batch_size} is the global batch and must divide by the "
                         f"{mesh.size} devices of the {jax.process_count()} process(es)")


def open_checkpoints(workdir, run: RunConfig) -> TrainCheckpoints:
    return TrainCheckpoints(workdir, keep=run.keep, best_metric=BEST_METRIC if run.val_pairs else None)


def run_record(model_cfg: ModelConfig, train_cfg: TrainConfig, run: RunConfig, command: str | None) -> dict:
    """What config.json records (the model first, so the folder loads as a model)."""
    meta = {"model": model_cfg.to_dict(), "train": dataclasses.asdict(train_cfg), RUN_KEY: run.to_dict(),
            "data": run.data, "processes": jax.process_count()}
    if command is not None:
        meta["command"] = command
    return meta


def initial_weights(model_cfg: ModelConfig, run: RunConfig, ckpts: TrainCheckpoints, workdir,
                    meta: dict) -> dict | None:
    """The --init weights, or None (none asked, or --resume with checkpoints present: the full state wins,
    so the day's command can always name both). Records the folder in `meta`."""
    if not run.init:
        return None
    if run.resume and ckpts.latest_step() is not None:
        if jax.process_index() == 0:
            logger.info(f"--resume: {workdir} has checkpoints, so --init {run.init} is not used")
        return None
    try:
        init_cfg, variables = load_model(run.init)
    except (CheckpointError, ValueError) as e:
        raise SetupError(f"--init {run.init}: {e}") from None
    if not same_model(init_cfg, model_cfg):
        raise SetupError(f"--init {run.init} holds a model that differs from --preset {run.preset}; "
                         "use the preset it was trained with")
    meta["init"] = str(Path(run.init).resolve())
    return variables


def start_state(model_cfg: ModelConfig, train_cfg: TrainConfig, run: RunConfig, mesh, ckpts: TrainCheckpoints,
                workdir, init_vars=None):
    """-> (state, loader start). The same state on every process, as global arrays replicated over the
    mesh: fresh (or from `init_vars`), or with --resume the newest checkpoint that restores (newer
    damaged ones are moved aside with a warning). A folder with checkpoints needs --resume."""
    state = replicate(create_state(model_cfg, train_cfg, init_vars), mesh)
    lead = jax.process_index() == 0
    if ckpts.latest_step() is None:
        return state, None
    if not run.resume:
        raise SetupError(f"{workdir} already has checkpoints; pass --resume or use a new --ckpt-dir")
    old = ckpts.read_config()
    check_resumable(old, model_cfg, train_cfg, run, workdir)
    try:  # every process takes part; arrays come back replicated
        state, extra, damaged = restore_newest_intact(ckpts, state)
    except CheckpointError as e:
        raise SetupError(str(e)) from None
    for bad_step, why, moved in damaged:
        if lead:
            logger.warning(f"warning: checkpoint {ckpts.path / 'last' / str(bad_step)} does not restore ({why}); "
                        f"moved to {moved}, going on from step {int(jax.device_get(state.step))}")
    if lead:
        was, now = (old or {}).get("processes", 1), jax.process_count()
        logger.info(f"resumed from step {int(state.step)} ({workdir})"
                 + (f"; written by {was} processes, now {now}" if was != now else ""))
    return state, extra["loader"]  # a position in global batches: any process count reads on from there


class RunLog:
    """Process 0's reporting: the progress bar, <workdir>/metrics.jsonl and the messages of the steps (through
    `logger`, INFO); other processes: silent."""

    def __init__(self, workdir, run: RunConfig, initial: int):
        from tqdm import tqdm

        self.lead = jax.process_index() == 0
        self.file = open(Path(workdir) / METRICS_FILE, "a") if self.lead else None
        self.bar = tqdm(total=run.steps, initial=initial, disable=not self.lead or not run.progress,
                        dynamic_ncols=True)

    def record(self, entry: dict) -> None:
        if self.file:
            self.file.write(json.dumps(entry) + "\n")
            self.file.flush()

    def training(self, step: int, metrics: dict, pairs_per_s: float) -> None:
        self.bar.set_postfix(loss=f"{metrics['loss']:.3f}", lr=f"{metrics['lr']:.1e}", pairs_s=f"{pairs_per_s:.2f}")
        self.record({"step": step, "pairs_per_s": pairs_per_s, **metrics})

    def validation(self, step: int, scores: dict) -> None:
        self.record({"step": step, **{k if k.startswith("val") else f"val_{k}": v for k, v in scores.items()}})
        self.say(f"step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))

    def say(self, message: str) -> None:
        if self.lead:
            logger.info(message)

    def close(self) -> None:
        self.bar.close()
        if self.file:
            self.file.close()


def should_log(step: int, first: int, run: RunConfig) -> bool:
    return step % LOG_EVERY == 0 or step == run.steps or step == first + 1


def should_validate(step: int, run: RunConfig) -> bool:
    return bool(run.val_pairs) and (step % run.val_every == 0 or step == run.steps)


def should_save(step: int, run: RunConfig, validated: bool) -> bool:
    return step % run.save_every == 0 or step == run.steps or validated


def validate_held_out(state, model_cfg: ModelConfig, data: Data) -> dict[str, float]:
    """Held-out scores of the state's weights (this process's copy) plus BEST_METRIC."""
    scores = held_out_scores(local_replica(variables_of(state)), model_cfg, data.source, data.val_idx)
    scores[BEST_METRIC] = scores.get("auc5", scores["precision"])
    return scores


def save(ckpts: TrainCheckpoints, progress: Progress, loader, scores: dict | None = None) -> None:
    ckpts.save(progress.state, {"loader": loader.state(), "metrics": scores or {}}, scores)


def one_step(progress: Progress, step_fn, loader, mesh, signal_hook=None) -> dict:
    """The next global batch through the jitted step; -> its metrics (device arrays, not waited for)."""
    batch = shard_batch(next(loader), mesh)
    out = step_fn(progress.state, batch)
    state, metrics = signal_hook(progress.step, *out) if signal_hook else out
    progress.state, progress.step = state, progress.step + 1
    return metrics


def run_steps(progress: Progress, step_fn, loader, mesh, model_cfg, run: RunConfig, data: Data,
              ckpts: TrainCheckpoints, log: RunLog) -> int:
    """Steps up to run.steps with logging, validation and saves. -> 0, or 130 when stopped or aborted,
    or 1 after an unexpected error (saved first where one process can)."""
    t0, first = time.time(), progress.step
    stop = StopRequest(jax.process_count(), STOP_CHECK_EVERY)
    signal_hook, fail_hook = test_signal_hook(), test_fail_hook()
    try:
        while progress.step < run.steps:
            if stop.agreed(progress.step):
                break
            m = one_step(progress, step_fn, loader, mesh, signal_hook)
            step = progress.step
            fail_hook(step)
            if should_log(step, first, run):
                progress.metrics = {k: float(v) for k, v in jax.device_get(m).items()}
                log.training(step, progress.metrics, (step - first) * loader.batch_size
                             / max(time.time() - t0, 1e-9))
            log.bar.update(1)
            scores = None
            if should_validate(step, run):
                scores = validate_held_out(progress.state, model_cfg, data)
                log.validation(step, scores)
            if should_save(step, run, scores is not None):
                save(ckpts, progress, loader, scores)
        if stop.requested and progress.step < run.steps:  # (a stop asked after the last step: the run is complete)
            log.say(f"stopped at step {progress.step}: saving")
            if not ckpts.has_step(progress.step):
                save(ckpts, progress, loader)
            return 130
        return 0
    except KeyboardInterrupt:  # the second signal: abort at once
        logger.warning(f"process {jax.process_index()} aborted at step {progress.step} without saving: resume from "
                       "the last checkpoint")
        return 130
    except Exception:  # noqa: BLE001 - anything else: keep the steps done so far, then report it
        logger.error(f"{PROG}: unexpected error at step {progress.step}", exc_info=True)
        saved = save_after_error(ckpts, progress, loader)
        logger.error(f"{PROG}: error at step {progress.step}: "
                  + (f"saved a checkpoint at step {progress.step}; fix the cause and continue with --resume" if saved
                     else "no checkpoint could be written; resume from the last periodic one"))
        return 1
    finally:
        stop.restore()


def save_after_error(ckpts: TrainCheckpoints, progress: Progress, loader) -> bool:
    """Save the step reached after an unexpected error, if possible: one process alone cannot write a
    multi-process checkpoint (Orbax waits for all), and a state donated to a failed step is gone."""
    if jax.process_count() != 1 or any(getattr(x, "is_deleted", lambda: False)() for x in
                                       jax.tree.leaves(progress.state)):
        return False
    try:
        if not ckpts.has_step(progress.step):
            save(ckpts, progress, loader)
        return True
    except Exception as e:  # noqa: BLE001
        logger.error(f"{PROG}: could not save after the error: {e}")
        return False


def export(model_cfg: ModelConfig, run: RunConfig, state, meta: dict) -> None:
    """Every process takes part in the Orbax write; process 0 writes config.json."""
    from topicfm_jax.checkpoint import save_model

    out = save_model(run.export, model_cfg, jax.device_get(variables_of(state)), extra={"train": meta},
                     overwrite=run.force)
    if jax.process_index() == 0:
        logger.info(f"exported {out}")


def report(data: Data, progress: Progress) -> None:
    """Process 0: photos that failed to decode (a warning), and the last training metrics as one JSON line
    (INFO: train.py's last line on stdout)."""
    if jax.process_index() != 0:
        return
    failures = getattr(getattr(data.source, "reader", None), "read_failures", None)
    if failures:
        logger.warning(f"warning: skipped {len(failures)} photo(s) that failed to decode: "
                       f"{', '.join(sorted(failures))}")
    logger.info(json.dumps({"step": progress.step, **progress.metrics}))


def train(model_cfg: ModelConfig, train_cfg: TrainConfig, run: RunConfig, workdir, *,
          command: str | None = None) -> int:
    """Train into the run folder `workdir` (checkpoints, config.json, metrics.jsonl). -> 0 / 130 / 1 (see
    the module doc); SetupError before any training. `command` is recorded in config.json."""
    from topicfm_jax.data.loader import Loader

    check_export_target(run)
    data = build_data(train_cfg, run)
    mesh = make_mesh()  # every device of every process
    check_batch(train_cfg, mesh)
    ckpts = open_checkpoints(workdir, run)
    meta = run_record(model_cfg, train_cfg, run, command)
    init_vars = initial_weights(model_cfg, run, ckpts, workdir, meta)
    state, start = start_state(model_cfg, train_cfg, run, mesh, ckpts, workdir, init_vars)
    ckpts.write_config(meta)  # process 0 only

    step_fn = compiled_step(model_cfg, train_cfg, mesh)
    loader = Loader(data.source, train_cfg.batch_size, train_cfg.seed, mesh=None, start=start,
                    indices=data.train_idx, num_workers=run.workers)
    progress = Progress(state, int(jax.device_get(state.step)))
    log = RunLog(workdir, run, progress.step)
    try:
        rc = run_steps(progress, step_fn, loader, mesh, model_cfg, run, data, ckpts, log)
    finally:
        log.close()
        loader.close()
    if rc:
        return rc
    if run.export:
        export(model_cfg, run, progress.state, meta)
    report(data, progress)
    ckpts.close()
    return 0
