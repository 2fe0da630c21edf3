"""Train TopicFM.

    python train.py --preset small --data synthetic --steps 200 --batch-size 2 --ckpt-dir runs/small
    python train.py --preset outdoor --data megadepth --data-dir /data/megadepth \
        --index /data/megadepth/index/scene_info_0.1_0.7 --steps 100000 --batch-size 8 --ckpt-dir runs/md
    python train.py ... --resume            # continue from the latest checkpoint in --ckpt-dir

Several hosts (JAX's multi-controller runtime; see docs/training.md, "Several machines"):
    python train.py ... --coordinator HOST:PORT --num-processes N --process-id I
Run the same command on every host (only --process-id differs); --batch-size is the global batch.
Each process reads its share of every global batch; process 0 logs, shows the progress bar and
writes config.json / metrics.jsonl; all processes write the checkpoints together (--ckpt-dir on a
shared filesystem). A checkpoint resumes on any process count whose devices divide --batch-size.

This file only parses the flags (topicfm_jax.training.flags), joins the other processes and calls
topicfm_jax.training.loop.train(model config, train config, run config, --ckpt-dir); the run
folder's config.json records all three (its "run" key: the RunConfig of training/run_config.py).

Stopping: SIGINT (Ctrl-C) or SIGTERM only asks for a stop. The step in flight finishes, then the
run saves a checkpoint at the step reached and exits 130; with several processes, all agree at the
next check (every 10 steps) on the step to stop at and save together. A second signal aborts at
once, without saving.

Messages: the library's (`logging`, logger `topicfm_jax`) are shown as plain lines while main() runs,
INFO on stdout and warnings and errors on stderr (`topicfm_jax.utils.log.terminal_messages`).
"""

from __future__ import annotations

import sys

from topicfm_jax.utils.log import terminal_messages


def main(argv=None) -> int:
    with terminal_messages():
        return _main(argv)


def _main(argv=None) -> int:
    from topicfm_jax.utils.host_memory import keep_freed_memory

    keep_freed_memory()  # before the first JAX computation (and any other thread), see utils.host_memory
    from topicfm_jax.training import flags
    from topicfm_jax.training.run_config import SetupError

    args = flags.parse_args(argv, __doc__)
    try:
        if flags.distributed(args):
            from topicfm_jax.parallel import init_distributed

            try:
                init_distributed(args.coordinator, args.num_processes, args.process_id)  # before any other JAX call
            except ValueError as e:
                raise SetupError(str(e)) from None
        from topicfm_jax.training.loop import train

        model_cfg, train_cfg, run_cfg = flags.configs(args)
        command = " ".join(["python", "train.py", *(argv if argv is not None else sys.argv[1:])])
        return train(model_cfg, train_cfg, run_cfg, args.ckpt_dir, command=command)
    except SetupError as e:  # every setting, input or run folder that stops the run before it trains
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
