"""`topicfm-jax` command line: convert, parity, pack, match, and the SfM commands (reconstruct, localize,
match-pairs, merge-shards: `cli.sfm`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from topicfm_jax.cli.common import fail
from topicfm_jax.config import PRESETS


def cmd_convert(args) -> int:
    from topicfm_jax.checkpoint import OutputExistsError, check_output_dir, save_model
    from topicfm_jax.config import ConfigError, from_reference_config, preset
    from topicfm_jax.reference.convert import WeightsError, load_reference_weights

    try:
        check_output_dir(args.out_dir, args.force, "--force")  # before the (slow) read
        if args.reference_config:
            f = Path(args.reference_config)
            try:
                meta = json.loads(f.read_text())
            except json.JSONDecodeError as e:
                raise ConfigError(f"{f}: not valid JSON ({e})") from e
            cfg = from_reference_config(meta)
        else:
            cfg = preset(args.preset)
        variables = load_reference_weights(args.weights, cfg)
        out = save_model(args.out_dir, cfg, variables, extra={"source": str(Path(args.weights).resolve())},
                         overwrite=args.force)
    except OutputExistsError as e:
        return fail(str(e))
    except (ConfigError, WeightsError, FileNotFoundError, ImportError) as e:
        return fail(str(e))
    except OSError as e:
        return fail(f"cannot write {args.out_dir}: {e}")
    print(f"wrote {out} (config.json + variables/); load with Matcher.from_checkpoint('{out}')")
    return 0


def cmd_parity(args) -> int:
    from topicfm_jax.reference.parity import format_table, run_parity

    folder = Path(args.fixture_dir)
    for f in ("config.json", "inputs.npz", "outputs.npz"):
        if not (folder / f).exists():
            return fail(f"{folder / f} not found: a fixture folder holds config.json, inputs.npz, outputs.npz "
                         "and weights (see docs/checkpoints.md, 'Fixture format')")
    rows = run_parity(folder, args.weights)
    print(format_table(rows))
    bad = [r for r in rows if not r.ok]
    print(f"\n{len(rows) - len(bad)}/{len(rows)} checks within tolerance")
    return 1 if bad else 0


def _steps(text: str) -> list[int]:
    """'1000,1250,1500' -> [1000, 1250, 1500] (argparse type of --average)."""
    try:
        steps = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated steps such as 1000,1250,1500, got {text!r}"
                                         ) from None
    if len(steps) < 2 or len(set(steps)) != len(steps):
        raise argparse.ArgumentTypeError(f"expected two or more different steps, got {text!r}")
    return steps


def _read_variables(src: Path, args):
    """(cfg, variables, what was read) for cmd_pack: a model folder, one step of a run, or an average of steps."""
    from topicfm_jax.checkpoint import CheckpointError, TrainCheckpoints, load_config, load_model
    from topicfm_jax.training.averaging import average_variables

    if args.average and (args.step is not None or args.latest):
        raise CheckpointError("--average names the steps to pack; leave out --step and --latest")
    if args.step is None and not args.latest and not args.average:
        cfg, variables = load_model(src)
        return cfg, variables, {"step": None}
    cfg = load_config(src)
    if not (src / "last").is_dir():  # TrainCheckpoints would create it (reading never writes)
        raise CheckpointError(f"{src}: no training checkpoints (last/) for --step, --latest or --average")
    ck = TrainCheckpoints(src)
    try:
        if args.average:
            return cfg, average_variables([ck.restore_variables(s) for s in args.average]), {
                "step": None, "averaged_steps": args.average}
        step = args.step if args.step is not None else ck.latest_step()
        return cfg, ck.restore_variables(step), {"step": step}
    finally:
        ck.close()


def cmd_pack(args) -> int:
    """Training run (or model directory) -> compact model directory (config.json + float16 npz)."""
    import numpy as np

    from topicfm_jax.checkpoint import CheckpointError, OutputExistsError, check_output_dir, save_packed
    from topicfm_jax.training.averaging import AveragingError

    src = Path(args.src)
    try:
        check_output_dir(args.out_dir, args.force, "--force")  # before the read
        cfg, variables, read = _read_variables(src, args)
    except (CheckpointError, OutputExistsError, FileNotFoundError, AveragingError) as e:
        return fail(str(e))
    except Exception as e:  # noqa: BLE001 - Orbax raises many types for a damaged training step
        from topicfm_jax.checkpoint import _short

        return fail(f"cannot read the checkpoint in {src}: {_short(e)}")
    meta = json.loads((src / "config.json").read_text())
    extra = {k: v for k, v in meta.items() if k != "model"}
    extra["packed_from"] = {"dir": str(src.resolve()), **read, "dtype": args.dtype}
    if args.bn_pairs:
        from tqdm import tqdm

        from topicfm_jax.inference.variables import pooled_batch_stats
        from topicfm_jax.training.averaging import run_batches
        from topicfm_jax.training.run_config import SetupError

        try:
            batches = run_batches(meta, args.bn_pairs, args.bn_seed)
            bar = tqdm(batches, desc="BatchNorm statistics", unit="batch", disable=args.no_progress, file=sys.stderr)
            variables = pooled_batch_stats(cfg, variables, bar)
        except (ValueError, SetupError) as e:  # AveragingError, the pairs' own errors (unequal sizes)
            return fail(f"--bn-pairs: {src}: {e}")
        extra["packed_from"]["bn_pairs"] = {"pairs": args.bn_pairs, "seed": args.bn_seed}
    try:
        out = save_packed(args.out_dir, cfg, variables, extra, dtype=np.dtype(args.dtype), overwrite=args.force)
    except OutputExistsError as e:
        return fail(str(e))
    except OSError as e:
        return fail(f"cannot write {args.out_dir}: {e}")
    size = (out / "variables.npz").stat().st_size / 2**20
    print(f"wrote {out} (config.json + variables.npz, {args.dtype}, {size:.1f} MiB)")
    return 0


def cmd_match(args) -> int:
    from topicfm_jax.cli.match import run_match

    return run_match(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="topicfm-jax", description="TopicFM feature matching in JAX")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("convert", help="official PyTorch checkpoint -> Orbax model directory")
    c.add_argument("weights", help="model_best.ckpt (Lightning), a .pth state dict, or .npz with reference names")
    c.add_argument("out_dir")
    c.add_argument("--preset", default="outdoor", help=f"config preset: {', '.join(PRESETS)} (TopicFM+: "
                   "topicfm_fast.ckpt -> fast, topicfm_plus.ckpt -> plus)")
    c.add_argument("--reference-config", help="JSON with the reference's lowered model config (overrides --preset)")
    c.add_argument("--force", action="store_true", help="replace a non-empty out_dir (once the new one is complete)")
    c.set_defaults(func=cmd_convert)

    r = sub.add_parser("parity", help="compare against a reference fixture folder, stage by stage")
    r.add_argument("fixture_dir")
    r.add_argument("--weights", help="weights file name inside the folder (default: first found)")
    r.set_defaults(func=cmd_parity)

    k = sub.add_parser("pack", help="training run or model directory -> compact model (float16 npz)")
    k.add_argument("src", help="train.py --ckpt-dir, or a model directory")
    k.add_argument("out_dir")
    k.add_argument("--step", type=int, help="training step to pack (default: best, else latest)")
    k.add_argument("--latest", action="store_true", help="pack the latest step rather than the best")
    k.add_argument("--average", type=_steps, metavar="STEPS",
                   help="pack the mean of these steps' weights, e.g. 1000,1250,1500 (late steps of one run)")
    k.add_argument("--bn-pairs", type=int, default=0, metavar="N",
                   help="recompute the BatchNorm statistics over N of the run's own training pairs (default 0: keep)")
    k.add_argument("--bn-seed", type=int, default=0, help="which training pairs --bn-pairs draws (default 0)")
    k.add_argument("--no-progress", action="store_true", help="no progress bar for --bn-pairs")
    k.add_argument("--dtype", default="float16", choices=["float16", "float32"])
    k.add_argument("--force", action="store_true", help="replace a non-empty out_dir (once the new one is complete)")
    k.set_defaults(func=cmd_pack)

    m = sub.add_parser("match", help="match two images and draw the matches")
    m.add_argument("image0", help="first image (any file OpenCV reads: jpg, png, tif, ...; gray or colour)")
    m.add_argument("image1", help="second image, any size (both are resized by the preset's rule)")
    m.add_argument("--weights", help="model directory (topicfm-jax convert / train.py); default: shipped weights")
    m.add_argument("--preset", help=f"preset of the shipped weights or of --random-weights: {', '.join(PRESETS)}")
    m.add_argument("--out", default="matches.png", help="match picture (PNG)")
    m.add_argument("--json", help="write matches to .json or .npz")
    m.add_argument("--topics", action="store_true", help="also draw the covisible topics")
    m.add_argument("--max-matches", type=int, help="size of the match buffer")
    m.add_argument("--threshold", type=float, help="coarse confidence threshold (default: the preset's)")
    m.add_argument("--resize", type=int, help="resize size for the preset's rule (e.g. longer side)")
    m.add_argument("--random-weights", action="store_true", help="random weights (plumbing only)")
    m.add_argument("--ransac", default="F", type=lambda v: "none" if v.lower() == "none" else v.upper(),
                   choices=["F", "H", "none"], help="geometric check: F (default), H or none (OpenCV USAC_MAGSAC)")
    m.add_argument("--ransac-px", type=float, help="check threshold in original pixels (default 1.0 for F, 3.0 for H)")
    m.add_argument("--precision", choices=["exact", "fast"],
                   help="precision policy (default: the model's, exact); fast: bfloat16 products, and on a CPU "
                        "with bf16 units (avx512_bf16, amx_bf16) the backbone's convolutions as bf16 GEMMs too")
    m.add_argument("--scale-search", metavar="FACTORS",
                   help="match at these relative scales of image1 against image0 (comma list, e.g. 1,0.5,2: "
                        "for zoomed pairs) and keep the one with the most inliers; default: off")
    m.set_defaults(func=cmd_match)

    from topicfm_jax.cli.sfm import add_commands

    add_commands(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from topicfm_jax.utils.host_memory import keep_freed_memory
    from topicfm_jax.utils.log import terminal_messages

    keep_freed_memory()  # before the first JAX computation, see host_memory
    with terminal_messages(info_stream="stderr"):  # the library's messages: lines on stderr (stdout: the results)
        return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
