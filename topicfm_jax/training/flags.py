"""train.py's command line: the flags, their checks, and flags -> (ModelConfig, TrainConfig, RunConfig).

The defaults come from the dataclasses (`RunConfig`, `TrainConfig`, `HomographyConfig`), not from
here. A value argparse cannot parse ends in argparse's own exit 2; a combination the configs refuse
raises `SetupError` with the flag named (train.py prints it as one line and exits 2).
"""

from __future__ import annotations

import argparse
import dataclasses

from topicfm_jax.config import LOSS_BALANCES, PRESETS, LossConfig, TrainConfig, preset
from topicfm_jax.data.augment import PHOTOMETRIC_PRESETS
from topicfm_jax.data.sources import KINDS
from topicfm_jax.training.run_config import RunConfig, RunConfigError, SetupError, default

DISTRIBUTED_FLAGS = ("coordinator", "num_processes", "process_id")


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


def fraction(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    v = non_negative(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"{text} is not a number in [0, 1]")
    return v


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


def flag(field: str) -> str:
    """A RunConfig field's flag: save_every -> --save-every ('warp_*' -> --warp-*)."""
    return "--" + field.replace("_", "-")


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    tc = TrainConfig()
    h, w = tc.image_hw
    warp_scale = ",".join(f"{x:g}" for x in default("warp_scale"))
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=default("preset"), help="model preset: " + ", ".join(PRESETS))
    p.add_argument("--data", default=default("data"), choices=list(KINDS))
    p.add_argument("--data-dir", action="append",
                   help="photos folder (synthetic; default: scikit-image's photos; repeat the flag for several "
                   "folders, or give one comma-separated list; the word 'skimage' adds scikit-image's photos) "
                   "or dataset root")
    p.add_argument("--index", help="megadepth/scannet: scene-info npz, index list or folder")
    p.add_argument("--intrinsics", help="scannet: intrinsics npz")
    p.add_argument("--size", default=tc.image_hw, type=image_size,
                   help=f"synthetic pair size HxW (multiples of 16; default {h}x{w})")
    p.add_argument("--steps", type=positive_int, required=True,
                   help="total optimiser steps (a resumed run stops there too)")
    p.add_argument("--batch-size", type=positive_int, default=tc.batch_size,
                   help="global batch size (all devices, all processes)")
    p.add_argument("--lr", type=positive_float,
                   help=f"learning rate (default: {tc.canonical_lr:g} * batch / {tc.canonical_bs})")
    p.add_argument("--warmup-steps", type=count, default=tc.warmup_steps,
                   help=f"linear warm-up steps (default {tc.warmup_steps})")
    p.add_argument("--milestones", type=milestones, default=tc.milestones,
                   help=f"comma-separated steps where the lr halves (default {','.join(map(str, tc.milestones))})")
    p.add_argument("--fine-lr-scale", type=positive_float, default=tc.fine_lr_scale,
                   help="multiply the learning rate of the fine stage's own parameters (the fine network and "
                   f"the backbone's 1/4 and 1/2 decoder levels) by this (default {tc.fine_lr_scale:g})")
    p.add_argument("--seed", type=count, default=tc.seed)
    p.add_argument("--ckpt-dir", required=True)
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --ckpt-dir")
    p.add_argument("--init", help="start from the weights of a model folder (packed, exported or a training run) "
                   "with a fresh optimiser and schedule (set --warmup-steps for a short warm-up); with --resume, "
                   "used only when --ckpt-dir has no checkpoint yet")
    p.add_argument("--save-every", type=positive_int, default=default("save_every"))
    p.add_argument("--keep", type=positive_int, default=default("keep"),
                   help="keep the last N checkpoints (plus the best)")
    p.add_argument("--val-every", type=positive_int, default=default("val_every"))
    p.add_argument("--val-pairs", type=count, default=default("val_pairs"),
                   help="held-out pairs for validation (0: none)")
    p.add_argument("--epoch-length", type=positive_int, help="synthetic: pairs per epoch")
    p.add_argument("--warp-rotation", type=non_negative, default=default("warp_rotation"),
                   help=f"synthetic: max rotation in degrees (default {default('warp_rotation'):g})")
    p.add_argument("--warp-scale", type=scale_range, default=default("warp_scale"),
                   help=f"synthetic: zoom range 'low,high' (default {warp_scale})")
    p.add_argument("--warp-perspective", type=non_negative, default=default("warp_perspective"),
                   help=f"synthetic: max corner shift, fraction of the size (default {default('warp_perspective'):g}, "
                   "below 0.25)")
    p.add_argument("--warp-mild-fraction", type=fraction, default=default("warp_mild_fraction"),
                   help="synthetic: share of pairs drawn from the default (mild) rotation, zoom and perspective "
                        f"ranges instead of the --warp-* ones (default {default('warp_mild_fraction'):g})")
    p.add_argument("--loss-balance", choices=list(LOSS_BALANCES),
                   help="how the pairs of a batch weigh in the coarse and topic losses: 'match', every GT match "
                   "the same (the reference), or 'pair', every pair the same, so that low-overlap pairs (strong "
                   f"zoom) count as much as mild ones (default: the preset's, '{LossConfig.balance}')")
    p.add_argument("--photometric", choices=list(PHOTOMETRIC_PRESETS), default=default("photometric"),
                   help="synthetic: photometric augmentation ranges (topicfm_jax.data.augment)")
    p.add_argument("--workers", type=positive_int, default=default("workers"), help="reader threads")
    p.add_argument("--export", help="also write the final model directory (config.json + variables/) here "
                   "(a new or empty folder; --force replaces an existing one once the new one is complete)")
    p.add_argument("--force", action="store_true", help="--export may replace a non-empty folder")
    p.add_argument("--coordinator", help="multi-process runs: HOST:PORT where process 0 listens (default: "
                   "$JAX_COORDINATOR_ADDRESS)")
    p.add_argument("--num-processes", type=positive_int, help="multi-process runs: the number of processes (hosts)")
    p.add_argument("--process-id", type=count, help="multi-process runs: this process's rank, 0 .. N-1")
    p.add_argument("--no-progress", action="store_true")
    return p


def parse_args(argv=None, description: str | None = None) -> argparse.Namespace:
    return build_parser(description).parse_args(argv)


def distributed(args: argparse.Namespace) -> bool:
    """Whether the flags ask for a multi-process run (then `parallel.init_distributed` comes first)."""
    return any(getattr(args, k) is not None for k in DISTRIBUTED_FLAGS)


def check_data_flags(args: argparse.Namespace) -> None:
    """The dataset flags that --data megadepth/scannet need (the data layer names its own parameters)."""
    if args.data == "synthetic":
        return
    if not args.data_dir:
        raise SetupError(f"--data {args.data} needs --data-dir, the dataset root (got None)")
    if len(args.data_dir) > 1:
        raise SetupError(f"--data {args.data} takes one --data-dir, the dataset root (got {len(args.data_dir)})")
    if args.index is None:
        raise SetupError(f"--data {args.data} needs --index: the scene-info npz / index list of the split")


def configs(args: argparse.Namespace):
    """Parsed flags -> (ModelConfig, TrainConfig, RunConfig). SetupError names the flag at fault."""
    try:
        model = preset(args.preset)
    except ValueError as e:
        raise SetupError(f"--preset: {e}") from None
    if args.loss_balance is not None:
        model = model.replace(loss=dataclasses.replace(model.loss, balance=args.loss_balance))
    train = TrainConfig(batch_size=args.batch_size, lr=args.lr, seed=args.seed, image_hw=tuple(args.size),
                        warmup_steps=args.warmup_steps, milestones=tuple(args.milestones),
                        fine_lr_scale=args.fine_lr_scale)
    check_data_flags(args)
    try:
        run = RunConfig(
            steps=args.steps, preset=args.preset, data=args.data, data_dir=tuple(args.data_dir or ()),
            index=args.index, intrinsics=args.intrinsics, epoch_length=args.epoch_length,
            warp_rotation=args.warp_rotation, warp_scale=tuple(args.warp_scale),
            warp_perspective=args.warp_perspective,
            warp_mild_fraction=args.warp_mild_fraction, photometric=args.photometric, workers=args.workers,
            val_pairs=args.val_pairs, val_every=args.val_every, save_every=args.save_every, keep=args.keep,
            resume=args.resume, init=args.init, export=args.export, force=args.force,
            progress=not args.no_progress)
    except RunConfigError as e:
        raise SetupError(f"{flag(e.field)}: {e.message}") from None
    return model, train, run

