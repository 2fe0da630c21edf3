"""Orbax checkpoints: model export (config JSON + variables) and, for training, the CheckpointManager.

Model directory layout (written by `topicfm-jax convert` and by `train.py --export`):
    DIR/config.json      the ModelConfig as JSON
    DIR/variables/       Orbax PyTree checkpoint of {'params', 'batch_stats'}
or, compact (the weights shipped in the package, `save_packed`):
    DIR/variables.npz    the same arrays, float16, keys = flax paths joined by '/'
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
PACKED_FILE = "variables.npz"  # compact form for shipped weights (float16), see `save_packed`
WEIGHTS_ROOT = Path(__file__).resolve().parent / "weights"
DEFAULT_SHIPPED = "lite"


class CheckpointError(FileNotFoundError):
    pass


def save_model(path: str | Path, cfg: ModelConfig, variables, extra: dict | None = None) -> Path:
    """Write DIR/config.json and DIR/variables (Orbax). Returns the directory."""
    path = Path(path).resolve()
    path.mkdir(parents=True, exist_ok=True)
    meta = {"model": cfg.to_dict(), **(extra or {})}
    if jax.process_index() == 0:  # in a multi-process run every process calls this (Orbax needs all)
        (path / CONFIG_FILE).write_text(json.dumps(meta, indent=1))
    tree = jax.tree.map(lambda x: np.asarray(x), {k: variables[k] for k in ("params", "batch_stats")})
    ckptr = ocp.PyTreeCheckpointer()
    ckptr.save(path / VARIABLES_DIR, tree, force=True)
    return path


def save_packed(path: str | Path, cfg: ModelConfig, variables, extra: dict | None = None,
                dtype=np.float16) -> Path:
    """Write DIR/config.json and DIR/variables.npz with every array stored as `dtype`.

    The compact form of a model directory, for weights shipped inside the package; `load_model`
    reads it back as float32. Keys are the flax paths joined by '/'.
    """
    from flax import traverse_util

    path = Path(path).resolve()
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG_FILE).write_text(json.dumps({"model": cfg.to_dict(), **(extra or {})}, indent=1))
    flat = traverse_util.flatten_dict({k: variables[k] for k in ("params", "batch_stats")})
    np.savez_compressed(path / PACKED_FILE, **{"/".join(k): np.asarray(v).astype(dtype) for k, v in flat.items()})
    return path


def load_packed(file: str | Path) -> dict:
    from flax import traverse_util

    with np.load(file) as z:
        flat = {tuple(k.split("/")): z[k].astype(np.float32) for k in z.files}
    return traverse_util.unflatten_dict(flat)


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
    if (path / PACKED_FILE).exists():
        tree = load_packed(path / PACKED_FILE)
    elif var_dir.exists():
        tree = ocp.PyTreeCheckpointer().restore(var_dir)
    else:
        ckpts = TrainCheckpoints(path)
        try:
            tree = ckpts.restore_variables()
        finally:
            ckpts.close()
    variables = {"params": tree["params"], "batch_stats": tree.get("batch_stats", {})}
    _check_fits(cfg, variables, path)
    return cfg, variables


def _check_fits(cfg: ModelConfig, variables, path: Path) -> None:
    from topicfm_jax.convert import shape_mismatches

    bad = shape_mismatches(cfg, variables, what="file")
    if bad:
        raise CheckpointError(f"{path}: weights do not fit {path / CONFIG_FILE}: " + "; ".join(bad[:8]))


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


# --------------------------------------------------------------------------------------------
# Training checkpoints
# --------------------------------------------------------------------------------------------


def _item_handlers() -> dict:
    return {"state": ocp.StandardCheckpointHandler(), "extra": ocp.JsonCheckpointHandler()}


def _abstract(x):
    """A restore target leaf: shape, dtype and sharding of a jax array; numpy stays numpy."""
    if isinstance(x, jax.Array):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
    return np.asarray(x)


class TrainCheckpoints:
    """Orbax CheckpointManagers for a training run under DIR.

    DIR/config.json   model + train config (so DIR also loads with `Matcher.from_checkpoint`)
    DIR/last/<step>/  the last `keep` checkpoints: state (params, batch_stats, opt_state, step,
                      rng) and `extra` JSON (data-iterator position, metrics)
    DIR/best/<step>/  the best checkpoint by `best_metric` (higher is better), if one is given

    Orbax writes each step to a temporary folder and renames it when complete, so an
    interrupted save leaves the previous checkpoint as the latest loadable one.

    Multi-process runs: every process calls `save` and `restore` (Orbax synchronises them; DIR is
    on a filesystem all of them see). The state's global arrays are saved as they are (a replicated
    array is written once) and restored into the template's shardings, so a checkpoint written by
    N processes restores on any process count. `write_config` writes on process 0 only.
    """

    def __init__(self, path: str | Path, keep: int = 3, best_metric: str | None = None):
        self.path = Path(path).resolve()
        self.best_metric = best_metric
        opts = dict(enable_async_checkpointing=False, create=True)
        self.last = ocp.CheckpointManager(self.path / "last", item_handlers=_item_handlers(),
                                          options=ocp.CheckpointManagerOptions(max_to_keep=keep, **opts))
        self.best = None
        if best_metric:
            self.best = ocp.CheckpointManager(self.path / "best", item_handlers=_item_handlers(),
                                              options=ocp.CheckpointManagerOptions(
                max_to_keep=1, best_fn=lambda m: float(m[best_metric]), best_mode="max",
                keep_checkpoints_without_metrics=False, **opts))

    def write_config(self, meta: dict) -> None:
        if jax.process_index() != 0:
            return
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / CONFIG_FILE).write_text(json.dumps(meta, indent=1))

    def read_config(self) -> dict | None:
        f = self.path / CONFIG_FILE
        return json.loads(f.read_text()) if f.exists() else None

    @staticmethod
    def _tree(state) -> dict:
        return {"step": state.step, "params": state.params, "batch_stats": state.batch_stats,
                "opt_state": state.opt_state, "rng": state.rng}

    def save(self, state, extra: dict, metrics: dict | None = None) -> int:
        step = int(jax.device_get(state.step))
        tree = self._tree(state)  # jax arrays as they are: Orbax writes each shard from the process holding it
        args = ocp.args.Composite(state=ocp.args.StandardSave(tree), extra=ocp.args.JsonSave(extra))
        self.last.save(step, args=args, force=True)
        if self.best is not None and metrics and self.best_metric in metrics:
            self.best.save(step, args=args, metrics={k: float(v) for k, v in metrics.items()}, force=True)
        return step

    def latest_step(self) -> int | None:
        return self.last.latest_step()

    def has_step(self, step: int) -> bool:
        return step in self.last.all_steps()

    def restore(self, state_template, step: int | None = None):
        """-> (state, extra) of `step` (default latest) with the structure of `state_template`.

        Arrays come back with the template's shardings (jax arrays) or as numpy (numpy leaves): give
        a state replicated over the mesh (`parallel.replicate`) to restore global arrays across processes.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.path / 'last'}")
        target = jax.tree.map(_abstract, self._tree(state_template))
        try:
            got = self.last.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target), extra=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"checkpoint {self.path / 'last' / str(step)} does not fit the current model/optimiser "
                f"(different preset or config?): {e}") from e
        t = got["state"]
        want = jax.tree_util.tree_flatten_with_path(target)[0]
        have = dict(jax.tree_util.tree_flatten_with_path(t)[0])
        bad = [f"{jax.tree_util.keystr(k)}: checkpoint {np.shape(have.get(k))} vs model {np.shape(v)}"
               for k, v in want if k not in have or np.shape(have[k]) != np.shape(v)]
        if bad:
            raise CheckpointError(
                f"checkpoint {self.path / 'last' / str(step)} does not fit the current model/optimiser "
                f"(different preset or config?): {len(bad)} arrays differ, e.g. " + "; ".join(bad[:4]))
        state = state_template.replace(step=t["step"], params=t["params"], batch_stats=t["batch_stats"],
                                       opt_state=t["opt_state"], rng=t["rng"])
        return state, got["extra"]

    def restore_variables(self, step: int | None = None) -> dict:
        """params and batch_stats (numpy) without a template, on any machine and whatever mesh wrote them.

        `step` of last/, or by default the step in best/ (if any) or else the latest of last/.
        """
        mngr = self.last
        if step is None:
            best = self.best
            if best is None and (self.path / "best").is_dir():  # opened without best_metric (load_model)
                best = ocp.CheckpointManager(self.path / "best", item_handlers=_item_handlers(),
                                             options=ocp.CheckpointManagerOptions(
                                                 create=False, enable_async_checkpointing=False))
            if best is not None and best.latest_step() is not None:
                mngr = best  # it keeps one step, the best
            step = mngr.latest_step()
            if step is None:
                raise CheckpointError(
                    f"{self.path}: neither {VARIABLES_DIR}/ nor training checkpoints (last/, best/)")
        elif step not in self.last.all_steps():
            raise CheckpointError(f"no step {step} in {self.path / 'last'} (have {self.last.all_steps()})")
        # a numpy target from the metadata: the saved shardings name devices that may not exist here
        meta = mngr.item_metadata(step)["state"]
        target = jax.tree.map(lambda m: np.empty(m.shape, m.dtype), meta)
        got = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
        if mngr not in (self.last, self.best):
            mngr.close()
        return {"params": got["state"]["params"], "batch_stats": got["state"]["batch_stats"]}

    def close(self) -> None:
        self.last.close()
        if self.best is not None:
            self.best.close()
