"""Orbax checkpoints: model export (config JSON + variables) and, for training, the CheckpointManager.

Model directory layout (written by `topicfm-jax convert` and by `train.py --export`):
    DIR/config.json      the ModelConfig as JSON
    DIR/variables/       Orbax PyTree checkpoint of {'params', 'batch_stats'}
or, compact (the weights shipped in the package, `save_packed`):
    DIR/variables.npz    the same arrays, float16, keys = flax paths joined by '/'
A training directory (`train.py --ckpt-dir`) also works: it holds config.json and numbered
CheckpointManager steps; the latest (or best) step's params and batch_stats are loaded.

Writing (`save_model`, `save_packed`): a folder that exists and is not empty is refused
(`OutputExistsError`) unless `overwrite=True`. The new folder is written complete into a temporary
sibling (`.NAME.*.partial`) and renamed into place; with `overwrite=True` the old folder is moved
aside only then and deleted after the rename, so a crash leaves either the old folder or the new
one, never a mix. Loading never writes. A damaged folder raises `CheckpointError`, one line naming
the file and what is wrong.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import zipfile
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
    """A model folder that is missing, incomplete or damaged (one line: the file and what is wrong)."""


class OutputExistsError(FileExistsError):
    """The output folder exists and is not empty; pass overwrite=True (CLI: --force) to replace it."""


def _quiet_closed_loop(unraisable) -> None:
    """sys.unraisablehook that drops only Orbax/tensorstore's 'Event loop is closed' after a failed read.

    When one array of an Orbax restore fails, Orbax's event loop closes while tensorstore threads
    still complete the other reads; each completion then reports RuntimeError('Event loop is closed')
    as an unraisable exception (a traceback on stderr, after the real error). Everything else goes
    to the previous hook.
    """
    e = unraisable.exc_value
    if isinstance(e, RuntimeError) and str(e) == "Event loop is closed":
        return
    _previous_unraisablehook(unraisable)


if getattr(sys.unraisablehook, "__name__", "") != "_quiet_closed_loop":
    _previous_unraisablehook = sys.unraisablehook
    sys.unraisablehook = _quiet_closed_loop


def check_output_dir(path: str | Path, overwrite: bool = False, how: str = "overwrite=True") -> Path:
    """The resolved output folder; raises OutputExistsError if it exists and is not empty, unless `overwrite`.

    `how`: what to tell the user to pass to replace it (the CLI says '--force').
    """
    path = Path(path).resolve()
    if overwrite or not (path.exists() or path.is_symlink()):
        return path
    if not path.is_dir():
        raise OutputExistsError(f"{path} exists and is not a folder: refusing to replace it with a model folder; "
                                f"choose another path, or pass {how} to replace it")
    names = sorted(p.name for p in path.iterdir())
    if names:
        held = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        raise OutputExistsError(f"{path} is not empty (holds {held}): refusing to write a model into it; "
                                f"choose a new folder, or pass {how} to replace it")
    return path


def sync_processes(name: str) -> None:
    """A barrier across the processes of a multi-process run (nothing to do with one)."""
    if jax.process_count() > 1:
        ocp.multihost.sync_global_processes(name)


def _umask() -> int:
    u = os.umask(0)
    os.umask(u)
    return u


@contextlib.contextmanager
def staged_dir(path: str | Path, overwrite: bool = False, how: str = "overwrite=True"):
    """Context manager: yields a temporary sibling folder to write into; on success it becomes `path`.

    Refuses a non-empty `path` unless `overwrite` (see `check_output_dir`). The old folder, if any,
    is replaced only after the new one is complete: renamed aside, the new one renamed into place,
    then the old one deleted. On an exception the temporary folder is removed and `path` is untouched.
    Multi-process runs (every process calls it, as Orbax needs): the temporary name is the same on
    every process, process 0 creates, renames and cleans up, with barriers between.
    """
    path = check_output_dir(path, overwrite, how)
    lead = jax.process_index() == 0
    if lead:
        path.parent.mkdir(parents=True, exist_ok=True)
    if jax.process_count() > 1:
        tmp = path.parent / f".{path.name}.partial"
        if lead:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
        sync_processes(f"topicfm_staged_dir_create:{path}")
    else:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        if lead:
            os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700
        yield tmp
        sync_processes(f"topicfm_staged_dir_written:{path}")
        if lead:
            _replace_dir(tmp, path)
        sync_processes(f"topicfm_staged_dir_done:{path}")
    except BaseException:
        if lead:
            shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace_dir(new: Path, path: Path) -> None:
    """Rename the complete folder `new` to `path`, replacing what is there (moved aside, then deleted)."""
    if not (path.exists() or path.is_symlink()):
        os.rename(new, path)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    os.rmdir(old)
    os.rename(path, old)  # a folder or a file moves the same way
    try:
        os.rename(new, path)
    except BaseException:
        os.rename(old, path)  # put the old one back
        raise
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink()


def save_model(path: str | Path, cfg: ModelConfig, variables, extra: dict | None = None, *,
               overwrite: bool = False) -> Path:
    """Write DIR/config.json and DIR/variables (Orbax). Returns the directory.

    A non-empty DIR is refused (OutputExistsError) unless `overwrite`; the folder is written aside
    and renamed into place (see `staged_dir`), so a crash never leaves a mix of old and new files.
    """
    meta = {"model": cfg.to_dict(), **(extra or {})}
    tree = jax.tree.map(lambda x: np.asarray(x), {k: variables[k] for k in ("params", "batch_stats")})
    with staged_dir(path, overwrite) as tmp:
        if jax.process_index() == 0:  # in a multi-process run every process calls this (Orbax needs all)
            (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=1))
        ocp.PyTreeCheckpointer().save(tmp / VARIABLES_DIR, tree, force=True)
    return Path(path).resolve()


def save_packed(path: str | Path, cfg: ModelConfig, variables, extra: dict | None = None,
                dtype=np.float16, *, overwrite: bool = False) -> Path:
    """Write DIR/config.json and DIR/variables.npz with every array stored as `dtype`.

    The compact form of a model directory, for weights shipped inside the package; `load_model`
    reads it back as float32. Keys are the flax paths joined by '/'. A non-empty DIR is refused
    unless `overwrite`; written aside and renamed into place as `save_model`. Process 0 only.
    """
    from flax import traverse_util

    meta = json.dumps({"model": cfg.to_dict(), **(extra or {})}, indent=1)
    flat = traverse_util.flatten_dict({k: variables[k] for k in ("params", "batch_stats")})
    arrays = {"/".join(k): np.asarray(v).astype(dtype) for k, v in flat.items()}
    with staged_dir(path, overwrite) as tmp:
        (tmp / CONFIG_FILE).write_text(meta)
        np.savez_compressed(tmp / PACKED_FILE, **arrays)
    return Path(path).resolve()


def _short(e: BaseException, limit: int = 300) -> str:
    """An exception as one short line (tensorstore appends a long spec; pickle errors span lines)."""
    msg = str(e).split(" [tensorstore_spec=")[0].strip().splitlines()
    msg = msg[0] if msg else ""
    msg = msg if len(msg) <= limit else msg[:limit] + "..."
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def load_packed(file: str | Path) -> dict:
    from flax import traverse_util

    try:
        with np.load(file) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            flat = {tuple(k.split("/")): z[k].astype(np.float32) for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, AttributeError, TypeError) as e:
        raise CheckpointError(f"{file}: not a readable weights archive (.npz of arrays): {_short(e)}") from e
    return traverse_util.unflatten_dict(flat)


def load_config(path: str | Path) -> ModelConfig:
    """DIR/config.json -> ModelConfig. CheckpointError (naming the file) if missing, not JSON or not a config."""
    from topicfm_jax.config import ConfigError

    f = Path(path) / CONFIG_FILE
    if not f.exists():
        raise CheckpointError(f"{f} not found: a model directory holds {CONFIG_FILE} and {VARIABLES_DIR}/")
    try:
        meta = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{f}: not valid JSON ({e})") from e
    except OSError as e:
        raise CheckpointError(f"{f}: cannot be read ({_short(e)})") from e
    d = meta.get("model", meta) if isinstance(meta, dict) else meta
    if not isinstance(d, dict):
        raise CheckpointError(f"{f}: expected a JSON object with the model config, got {type(d).__name__}")
    unknown = sorted(set(d) - {fl.name for fl in dataclasses.fields(ModelConfig)})
    if unknown:
        raise CheckpointError(f"{f}: unknown model config keys {unknown} (written by another version, or edited?)")
    try:
        return ModelConfig.from_dict(d)
    except (ConfigError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"{f}: not a valid model config: {_short(e)}") from e


def load_model(path: str | Path) -> tuple[ModelConfig, dict]:
    """Read a model directory (or a training checkpoint directory) -> (cfg, variables). No torch."""
    path = Path(path).resolve()
    if not path.is_dir():
        raise CheckpointError(f"weights directory not found: {path}")
    cfg = load_config(path)
    var_dir = path / VARIABLES_DIR
    if (path / PACKED_FILE).exists():
        tree = load_packed(path / PACKED_FILE)
        where = path / PACKED_FILE
    elif var_dir.exists():
        where = var_dir
        try:
            tree = ocp.PyTreeCheckpointer().restore(var_dir)
        except Exception as e:  # noqa: BLE001 - Orbax / tensorstore raise many types for damaged files
            raise CheckpointError(f"{var_dir}: cannot read the Orbax checkpoint (damaged or incomplete?): "
                                  f"{_short(e)}") from e
    elif (path / "last").is_dir() or (path / "best").is_dir():
        where = path
        ckpts = TrainCheckpoints(path)
        try:
            tree = ckpts.restore_variables()
        except CheckpointError:
            raise
        except Exception as e:  # noqa: BLE001
            raise CheckpointError(f"{path}: cannot read the training checkpoint (damaged or incomplete?): "
                                  f"{_short(e)}") from e
        finally:
            ckpts.close()
    else:  # no TrainCheckpoints here: it would create last/ (loading never writes)
        raise CheckpointError(f"{path}: no weights next to {CONFIG_FILE}: expected {PACKED_FILE}, {VARIABLES_DIR}/ "
                              "or training checkpoints (last/, best/)")
    if not isinstance(tree, dict) or "params" not in tree:
        raise CheckpointError(f"{where}: holds no 'params' (not a TopicFM model?)")
    variables = {"params": tree["params"], "batch_stats": tree.get("batch_stats", {})}
    _check_fits(cfg, variables, path)
    return cfg, variables


def _check_fits(cfg: ModelConfig, variables, path: Path) -> None:
    from topicfm_jax.variable_shapes import shape_mismatches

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

    One CheckpointManager per folder (`max_to_keep=keep` in last/; one step, the best by `best_metric`,
    in best/). One manager with a preservation policy for both (Orbax's `AnyPreservationPolicy` of
    `LatestN` and `BestN`) would keep its steps in one folder, the best among the latest (DIR/<step>/):
    a manager has one directory, and a best step that is also one of the last is written to both
    folders here. That is not the layout that run folders hold and that `load_model`, `topicfm-jax
    pack --step` and the resume's handling of damaged steps read, so there are two managers.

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

        `step` of last/ or best/, or by default the step in best/ (if any) or else the latest of last/.
        """
        mngr, best = self.last, self.best
        if (step is None or step not in self.last.all_steps()) and best is None and (self.path / "best").is_dir():
            # opened without best_metric (load_model), and best/ is needed
            best = ocp.CheckpointManager(self.path / "best", item_handlers=_item_handlers(),
                                         options=ocp.CheckpointManagerOptions(
                                             create=False, enable_async_checkpointing=False))
        best_steps = best.all_steps() if best is not None else []
        if step is None:
            if best_steps:
                mngr = best  # it keeps one step, the best
            step = mngr.latest_step()
            if step is None:
                raise CheckpointError(
                    f"{self.path}: neither {VARIABLES_DIR}/ nor training checkpoints (last/, best/)")
        elif step not in self.last.all_steps():
            if step not in best_steps:
                raise CheckpointError(f"no step {step} in {self.path / 'last'} (have {self.last.all_steps()}) "
                                      f"or {self.path / 'best'} (have {list(best_steps)})")
            mngr = best
        # a numpy target from the metadata: the saved shardings name devices that may not exist here
        meta = mngr.item_metadata(step)["state"]
        target = jax.tree.map(lambda m: np.empty(m.shape, m.dtype), meta)
        got = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
        if best is not None and best is not self.best:
            best.close()
        return {"params": got["state"]["params"], "batch_stats": got["state"]["batch_stats"]}

    def close(self) -> None:
        self.last.close()
        if self.best is not None:
            self.best.close()
