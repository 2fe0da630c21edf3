"""Train TopicFM.

    python train.py --preset small --data synthetic --steps 200 --batch-size 2 --ckpt-dir runs/small
    python train.py --preset outdoor --data megadepth --data-dir /data/megadepth \
        --index /data/megadepth/index/scene_info_0.1_0.7 --steps 100000 --batch-size 8 --ckpt-dir runs/md
    python train.py ... --resume            # continue from the latest checkpoint in --ckpt-dir

Several hosts (JAX's multi-controller runtime; see README "Training on several machines"):
    python train.py ... --coordinator HOST:PORT --num-processes N --process-id I
Run the same command on every host (only --process-id differs); --batch-size is the global batch.
Each process reads its share of every global batch; process 0 logs, shows the progress bar and
writes config.json / metrics.jsonl; all processes write the checkpoints together (--ckpt-dir on a
shared filesystem). A checkpoint resumes on any process count whose devices divide --batch-size.

Reads top to bottom: config -> (distributed init) -> mesh -> data -> state (fresh or restored)
-> jitted sharded step -> loop with progress bar, JSONL metrics, periodic validation and
checkpoints -> final checkpoint (also on Ctrl-C or SIGTERM).

Stopping: SIGINT (Ctrl-C) or SIGTERM only asks for a stop. The step in flight finishes, then the
run saves a checkpoint at the step reached and exits 130; with several processes, all agree at the
next step boundary on the step to stop at and save together. A second signal aborts at once,
without saving.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path


def _number(kind, low: float, strict: bool, what: str):
    """argparse type: a `kind` number >= low (> low when strict), or a one-line error."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if v < low or (strict and v == low) or v != v:
            raise argparse.ArgumentTypeError(f"{text} is not {what}")
        return v

    return parse


positive_int = _number(int, 0, True, "a positive integer")
count = _number(int, 0, False, "an integer >= 0")
positive_float = _number(float, 0.0, True, "a positive number")
non_negative = _number(float, 0.0, False, "a number >= 0")


def image_size(text: str) -> tuple[int, int]:
    """'HxW' with H, W positive multiples of 16."""
    parts = text.lower().split("x")
    try:
        h, w = (int(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not HxW, e.g. 240x320") from None
    if h <= 0 or w <= 0 or h % 16 or w % 16:
        raise argparse.ArgumentTypeError(f"{text}: H and W must be positive multiples of 16, e.g. 240x320")
    return h, w


def scale_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'low,high', e.g. 0.8,1.25") from None
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError(f"{text}: need 0 < low <= high")
    return lo, hi


def milestones(text: str) -> tuple[int, ...]:
    try:
        ms = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not comma-separated steps, e.g. 30000,45000") from None
    if any(m <= 0 for m in ms) or list(ms) != sorted(set(ms)):
        raise argparse.ArgumentTypeError(f"{text}: milestones must be positive and increasing")
    return ms


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="small", help="model preset: outdoor, indoor, hpatches, small, lite")
    p.add_argument("--data", default="synthetic", choices=["synthetic", "megadepth", "scannet"])
    p.add_argument("--data-dir", action="append",
                   help="photos folder (synthetic; default: scikit-image's photos; repeat the flag for several "
                   "folders, or give one comma-separated list; the word 'skimage' adds scikit-image's photos) "
                   "or dataset root")
    p.add_argument("--index", help="megadepth/scannet: scene-info npz, index list or folder")
    p.add_argument("--intrinsics", help="scannet: intrinsics npz")
    p.add_argument("--size", default=(240, 320), type=image_size, help="synthetic pair size HxW (multiples of 16)")
    p.add_argument("--steps", type=positive_int, required=True,
                   help="total optimiser steps (a resumed run stops there too)")
    p.add_argument("--batch-size", type=positive_int, default=2, help="global batch size (all devices, all processes)")
    p.add_argument("--lr", type=positive_float, help="learning rate (default: 1e-2 * batch / 64)")
    p.add_argument("--warmup-steps", type=count, help="linear warm-up steps (default 1875)")
    p.add_argument("--milestones", type=milestones, help="comma-separated steps where the lr halves")
    p.add_argument("--seed", type=count, default=0)
    p.add_argument("--ckpt-dir", required=True)
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --ckpt-dir")
    p.add_argument("--init", help="start from the weights of a model folder (packed, exported or a training run) "
                   "with a fresh optimiser and schedule (set --warmup-steps for a short warm-up); with --resume, "
                   "used only when --ckpt-dir has no checkpoint yet")
    p.add_argument("--save-every", type=positive_int, default=200)
    p.add_argument("--keep", type=positive_int, default=3, help="keep the last N checkpoints (plus the best)")
    p.add_argument("--val-every", type=positive_int, default=200)
    p.add_argument("--val-pairs", type=count, default=8, help="held-out pairs for validation (0: none)")
    p.add_argument("--epoch-length", type=positive_int, help="synthetic: pairs per epoch")
    p.add_argument("--warp-rotation", type=non_negative, help="synthetic: max rotation in degrees (default 25)")
    p.add_argument("--warp-scale", type=scale_range, help="synthetic: zoom range 'low,high' (default 0.8,1.25)")
    p.add_argument("--warp-perspective", type=non_negative,
                   help="synthetic: max corner shift, fraction of the size (default 0.1, below 0.25)")
    p.add_argument("--photometric", choices=["default", "strong", "none"], default="default",
                   help="synthetic: photometric augmentation ranges (topicfm_jax.data.augment)")
    p.add_argument("--workers", type=positive_int, default=4, help="reader threads")
    p.add_argument("--export", help="also write the final model directory (config.json + variables/) here "
                   "(a new or empty folder; --force replaces an existing one once the new one is complete)")
    p.add_argument("--force", action="store_true", help="--export may replace a non-empty folder")
    p.add_argument("--coordinator", help="multi-process runs: HOST:PORT where process 0 listens (default: "
                   "$JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=positive_int, help="multi-process runs: the number of processes (hosts)")
    p.add_argument("--process-id", type=count, help="multi-process runs: this process's rank, 0 .. N-1")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from topicfm_jax.utils.host_memory import keep_freed_memory

    keep_freed_memory()  # before the first JAX computation, see topicfm_jax.utils.host_memory
    import jax

    from topicfm_jax.training.parallel import init_distributed  # touches no device

    if args.coordinator or args.num_processes is not None or args.process_id is not None:
        try:
            init_distributed(args.coordinator, args.num_processes, args.process_id)  # before any other JAX call
        except ValueError as e:
            print(f"train.py: error: {e}", file=sys.stderr)
            return 2
    import numpy as np
    from tqdm import tqdm

    from topicfm_jax.checkpoint import CheckpointError, TrainCheckpoints, load_model, save_model
    from topicfm_jax.config import ModelConfig, TrainConfig, preset
    from topicfm_jax.data.loader import Loader, held_out, training_indices
    from topicfm_jax.data.sources import make_source
    from topicfm_jax.training.parallel import local_replica, make_mesh, replicate, shard_batch
    from topicfm_jax.training.resume import restore_newest_intact
    from topicfm_jax.training.step import create_state, jit_train_step, variables_of
    from topicfm_jax.training.stop import StopRequest, test_fail_hook, test_signal_hook
    from topicfm_jax.training.validation import validate

    lead = jax.process_index() == 0
    n_proc = jax.process_count()
    try:
        cfg = preset(args.preset)
    except ValueError as e:
        print(f"train.py: error: --preset: {e}", file=sys.stderr)
        return 2
    if args.export:
        from topicfm_jax.checkpoint import OutputExistsError, check_output_dir

        try:  # before any training: the export at the end must not fail on its folder
            check_output_dir(args.export, args.force, "--force")
        except OutputExistsError as e:
            print(f"train.py: error: --export: {e}", file=sys.stderr)
            return 2
    h, w = args.size
    tc_kw = dict(batch_size=args.batch_size, lr=args.lr, seed=args.seed, image_hw=(h, w))
    if args.warmup_steps is not None:
        tc_kw["warmup_steps"] = args.warmup_steps
    if args.milestones:
        tc_kw["milestones"] = args.milestones
    tc = TrainConfig(**tc_kw)

    geometry = None
    if args.warp_rotation is not None or args.warp_scale or args.warp_perspective is not None:
        from topicfm_jax.data.synthetic import HomographyConfig

        g = {}
        if args.warp_rotation is not None:
            g["max_rotation_deg"] = args.warp_rotation
        if args.warp_scale:
            g["scale_range"] = args.warp_scale
        if args.warp_perspective is not None:
            g["max_perspective"] = args.warp_perspective
        try:
            geometry = HomographyConfig(**g)
        except ValueError as e:
            print(f"train.py: error: --warp-*: {e}", file=sys.stderr)
            return 2
    from topicfm_jax.data.augment import PHOTOMETRIC_PRESETS

    try:
        data_dir = None if not args.data_dir else args.data_dir[0] if len(args.data_dir) == 1 else args.data_dir
        source = make_source(args.data, data_dir, args.index, (h, w), args.seed, args.intrinsics,
                             args.epoch_length, geometry, PHOTOMETRIC_PRESETS[args.photometric])
    except (FileNotFoundError, ValueError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    val_idx = held_out(source, args.val_pairs) if args.val_pairs else np.zeros(0, np.int64)
    train_idx = training_indices(source, val_idx)

    mesh = make_mesh()  # every device of every process
    if args.batch_size % mesh.size:
        print(f"train.py: error: --batch-size {args.batch_size} is the global batch and must divide by the "
              f"{mesh.size} devices of the {n_proc} process(es)", file=sys.stderr)
        return 2
    ckpts = TrainCheckpoints(args.ckpt_dir, keep=args.keep, best_metric="val_score" if args.val_pairs else None)
    meta = {"model": cfg.to_dict(), "train": dataclasses.asdict(tc), "data": args.data, "processes": n_proc,
            "command": " ".join(["python", "train.py", *(argv if argv is not None else sys.argv[1:])])}
    init_vars = None
    if args.init and args.resume and ckpts.latest_step() is not None:
        if lead:  # the full state wins: the day's command can always name both
            print(f"--resume: {args.ckpt_dir} has checkpoints, so --init {args.init} is not used")
    elif args.init:
        try:
            init_cfg, init_vars = load_model(args.init)
        except (CheckpointError, ValueError) as e:
            print(f"train.py: error: --init {args.init}: {e}", file=sys.stderr)
            return 2
        if init_cfg != cfg:
            print(f"train.py: error: --init {args.init} holds a model that differs from --preset {args.preset}; "
                  "use the preset it was trained with", file=sys.stderr)
            return 2
        meta["init"] = str(Path(args.init).resolve())
    # the same state on every process, as global arrays replicated over the whole mesh
    state = replicate(create_state(cfg, tc, init_vars), mesh)
    start = None
    if args.resume and ckpts.latest_step() is not None:
        old = ckpts.read_config()
        if old is not None and ModelConfig.from_dict(old["model"]) != cfg:
            print(f"train.py: error: {args.ckpt_dir} holds a different model config than --preset {args.preset}; "
                  "use another --ckpt-dir or the same preset", file=sys.stderr)
            return 2
        old_batch = (old or {}).get("train", {}).get("batch_size", args.batch_size)
        if old_batch != args.batch_size:
            print(f"train.py: error: {args.ckpt_dir} was trained with --batch-size {old_batch} (global); resume "
                  "with the same global batch size (the data position counts global batches)", file=sys.stderr)
            return 2
        try:  # every process takes part; arrays come back replicated
            state, extra, damaged = restore_newest_intact(ckpts, state)
        except CheckpointError as e:
            print(f"train.py: error: {e}", file=sys.stderr)
            return 2
        for bad_step, why, moved in damaged:
            if lead:
                print(f"warning: checkpoint {ckpts.path / 'last' / str(bad_step)} does not restore ({why}); "
                      f"moved to {moved}, going on from step {int(jax.device_get(state.step))}", file=sys.stderr)
        start = extra["loader"]  # a position in global batches: any process count reads on from there
        if lead:
            was = (old or {}).get("processes", 1)
            print(f"resumed from step {int(state.step)} ({args.ckpt_dir})"
                  + (f"; written by {was} processes, now {n_proc}" if was != n_proc else ""))
    elif ckpts.latest_step() is not None and not args.resume:
        print(f"train.py: error: {args.ckpt_dir} already has checkpoints; pass --resume or use a new --ckpt-dir",
              file=sys.stderr)
        return 2
    ckpts.write_config(meta)  # process 0 only

    step_fn = jit_train_step(cfg, tc, mesh)
    loader = Loader(source, args.batch_size, args.seed, mesh=None, start=start, indices=train_idx,
                    num_workers=args.workers)
    log = open(Path(args.ckpt_dir) / "metrics.jsonl", "a") if lead else None
    step = int(jax.device_get(state.step))
    bar = tqdm(total=args.steps, initial=step, disable=not lead or args.no_progress, dynamic_ncols=True)
    last_metrics: dict = {}

    def save(extra_metrics=None):
        ckpts.save(state, {"loader": loader.state(), "metrics": extra_metrics or {}}, extra_metrics)

    t0, n0 = time.time(), step
    stop = StopRequest()
    signal_hook, fail_hook = test_signal_hook(), test_fail_hook()
    try:
        while step < args.steps:
            if stop.agreed(n_proc):
                break
            batch = shard_batch(next(loader), mesh)
            state, m = signal_hook(step, *step_fn(state, batch))
            step += 1
            fail_hook(step)
            if step % 10 == 0 or step == args.steps or step == n0 + 1:
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                rate = (step - n0) * args.batch_size / max(time.time() - t0, 1e-9)
                bar.set_postfix(loss=f"{m['loss']:.3f}", lr=f"{m['lr']:.1e}", pairs_s=f"{rate:.2f}")
                if log:
                    log.write(json.dumps({"step": step, "pairs_per_s": rate, **m}) + "\n")
                    log.flush()
                last_metrics = m
            bar.update(1)
            val = None
            if args.val_pairs and (step % args.val_every == 0 or step == args.steps):
                # every process validates its local copy of the weights (the same numbers everywhere,
                # so all take the same checkpoint decisions); process 0 reports them
                val = validate(local_replica(variables_of(state)), cfg, source, val_idx)
                val["val_score"] = val.get("auc5", val["precision"])
                if log:
                    log.write(json.dumps({"step": step, **{f"val_{k}" if not k.startswith("val") else k: v
                                                          for k, v in val.items()}}) + "\n")
                    log.flush()
                if lead:
                    bar.write(f"step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in val.items()))
            if step % args.save_every == 0 or step == args.steps or val is not None:
                save(val)
        if stop.requested and step < args.steps:  # (a stop asked after the last step: the run is complete)
            if lead:
                bar.write(f"stopped at step {step}: saving")
            if not ckpts.has_step(step):
                save()
            return 130
    except KeyboardInterrupt:  # the second signal: abort at once
        print(f"process {jax.process_index()} aborted at step {step} without saving: resume from the last "
              "checkpoint", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - anything else: keep the steps done so far, then report it
        import traceback

        traceback.print_exc()
        saved = False
        # one process alone cannot write a multi-process checkpoint (Orbax waits for all): only with one
        if n_proc == 1 and not any(getattr(x, "is_deleted", lambda: False)() for x in jax.tree.leaves(state)):
            try:
                if not ckpts.has_step(step):
                    save()
                saved = True
            except Exception as e:  # noqa: BLE001
                print(f"train.py: could not save after the error: {e}", file=sys.stderr)
        print(f"train.py: error at step {step}: "
              + (f"saved a checkpoint at step {step}; fix the cause and continue with --resume" if saved
                 else "no checkpoint could be written; resume from the last periodic one"), file=sys.stderr)
        return 1
    finally:
        stop.restore()
        bar.close()
        loader.close()
        if log:
            log.close()
    if args.export:  # every process takes part in the Orbax write; process 0 writes config.json
        out = save_model(args.export, cfg, jax.device_get(variables_of(state)), extra={"train": meta},
                         overwrite=args.force)
        if lead:
            print(f"exported {out}")
    failures = getattr(getattr(source, "reader", None), "read_failures", None)
    if lead and failures:
        print(f"warning: skipped {len(failures)} photo(s) that failed to decode: {', '.join(sorted(failures))}",
              file=sys.stderr)
    if lead:
        print(json.dumps({"step": step, **last_metrics}))
    ckpts.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
