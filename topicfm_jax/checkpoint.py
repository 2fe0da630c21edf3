"""Orbax checkpoints: model export (config JSON + variables) and, for training, the CheckpointManager.

Model directory layout (written by `topicfm-jax convert` and by `train.py --export`):
    DIR/config.json      the ModelConfig as JSON
    DIR/variables/       Orbax PyTree checkpoint of {'params', 'batch_stats'}
A training directory (`train.py --ckpt-dir`) also works: it holds config.json and numbered
CheckpointManager steps; the latest (or best) step's params and batch_stats are loaded.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from topicfm_jax.config import ModelConfig

CONFIG_FILE = "config.json"
VARIABLES_DIR = "variables"
WEIGHTS_ROOT = Path(__file__).resolve().parent / "weights"
DEFAULT_SHIPPED = "lite"


class CheckpointError(FileNotFoundError):
    pass


def save_model(path: str | Path, cfg: ModelConfig, variables, extra: dict | None = None) -> Path:
    """Write DIR/config.json and DIR/variables (Orbax). Returns the directory."""
    path = Path(path).resolve()
    path.mkdir(parents=True, exist_ok=True)
    meta = {"model": cfg.to_dict(), **(extra or {})}
    (path / CONFIG_FILE).write_text(json.dumps(meta, indent=1))
    tree = jax.tree.map(lambda x: np.asarray(x), {k: variables[k] for k in ("params", "batch_stats")})
    ckptr = ocp.PyTreeCheckpointer()
    ckptr.save(path / VARIABLES_DIR, tree, force=True)
    return path


def load_config(path: str | Path) -> ModelConfig:
    f = Path(path) / CONFIG_FILE
    if not f.exists():
        raise CheckpointError(f"{f} not found: a model directory holds {CONFIG_FILE} and {VARIABLES_DIR}/")
    meta = json.loads(f.read_text())
    return ModelConfig.from_dict(meta.get("model", meta))


def load_model(path: str | Path) -> tuple[ModelConfig, dict]:
    """Read a model directory (or a training checkpoint directory) -> (cfg, variables). No torch."""
    path = Path(path).resolve()
    if not path.is_dir():
        raise CheckpointError(f"weights directory not found: {path}")
    cfg = load_config(path)
    var_dir = path / VARIABLES_DIR
    if var_dir.exists():
        tree = ocp.PyTreeCheckpointer().restore(var_dir)
    else:
        from topicfm_jax.training_checkpoint import restore_variables

        tree = restore_variables(path)
    variables = {"params": tree["params"], "batch_stats": tree.get("batch_stats", {})}
    _check_fits(cfg, variables, path)
    return cfg, variables


def _check_fits(cfg: ModelConfig, variables, path: Path) -> None:
    from flax import traverse_util

    from topicfm_jax.convert import expected_shapes

    want = expected_shapes(cfg)
    got = {k: tuple(np.shape(v)) for k, v in traverse_util.flatten_dict(variables).items()}
    bad = [f"{'/'.join(k)}: file {got.get(k)} vs config {s}" for k, s in want.items() if got.get(k) != s]
    extra = [("/".join(k)) for k in got if k not in want]
    if bad or extra:
        raise CheckpointError(
            f"{path}: weights do not fit {path / CONFIG_FILE}: " + "; ".join((bad + extra)[:8])
        )


def shipped_weights_dir(preset_name: str | None = None) -> Path:
    name = preset_name or DEFAULT_SHIPPED
    d = WEIGHTS_ROOT / name
    if not (d / CONFIG_FILE).exists():
        have = sorted(p.name for p in WEIGHTS_ROOT.glob("*") if (p / CONFIG_FILE).exists())
        raise CheckpointError(
            f"no shipped weights for preset {name!r} in {WEIGHTS_ROOT} (available: {have or 'none'}). "
            "Convert official weights with `topicfm-jax convert model_best.ckpt DIR` and pass --weights DIR, "
            "or train your own with `python train.py ...`"
        )
    return d
