"""Reference (PyTorch) state dict -> flax variables {'params', 'batch_stats'}.

One translation table from reference names to flax paths, for both generations (the flax modules
carry the reference's names: AAAI-23 `loftr_coarse.topic_transformers.N`, `loftr_fine.layers.N`;
TopicFM+ `coarse_net.feat_aug.N`, `fine_net.encoder_layers.N`, `fine_net.detector.N`; an index `.N`
becomes `_N`). The layout changes are stated once: conv OIHW -> HWIO, Linear [out, in] -> [in, out],
BatchNorm weight/bias/running_mean/running_var -> scale/bias/mean/var (the last two in
`batch_stats`), LayerNorm weight/bias -> scale/bias. A BatchNorm is told from a LayerNorm by its
running statistics (TopicFM+ names the ConvBlocks' BatchNorms `norm`, like its LayerNorms).

Reads a Lightning `.ckpt` (`state_dict`, keys prefixed `matcher.`), a plain `.pth` state dict,
or an `.npz` with the reference names. torch is imported only for `.ckpt`/`.pth`.
"""

from __future__ import annotations

import re
import warnings
import zipfile
from pathlib import Path

import numpy as np
from flax import traverse_util

from topicfm_jax.config import ModelConfig
from topicfm_jax.variable_shapes import expected_shapes


class WeightsError(ValueError):
    """The weights do not fit the model config (names the keys, shapes and config fields)."""


_IGNORED = re.compile(r"(^|\.)num_batches_tracked$")
_BN_LEAF = {"weight": ("params", "scale"), "bias": ("params", "bias"),
            "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}
_LN_LEAF = {"weight": "scale", "bias": "bias"}
_BN_STATS = ("running_mean", "running_var")


def batchnorm_modules(names) -> set[str]:
    """The module prefixes of a state dict's names that are BatchNorms: those with running statistics."""
    return {n.rsplit(".", 1)[0] for n in names if n.rsplit(".", 1)[-1] in _BN_STATS}


def translate(name: str, batchnorms: set[str] | None = None) -> tuple[str, tuple[str, ...], str]:
    """Reference key -> (collection, flax path, layout), layout in {'auto', 'same'}.

    `batchnorms`: the state dict's BatchNorm modules (`batchnorm_modules`); None: the AAAI-23 rule
    (a module named `bn*` is a BatchNorm), with running statistics marking any other.
    """
    parts = name.split(".")
    leaf = parts[-1]
    mods = parts[:-1]
    out: list[str] = []
    i = 0
    while i < len(mods):
        p = mods[i]
        nxt = mods[i + 1] if i + 1 < len(mods) else None
        if re.fullmatch(r"layer\d_outconv2", p) and nxt in ("0", "1"):
            out += [p, "block" if nxt == "0" else "conv"]
            i += 2
        elif nxt is not None and nxt.isdigit():  # a list entry: layer1.0, layers.3, feat_aug.1, mlp1.2, ...
            out.append(f"{p}_{nxt}")
            i += 2
        else:
            out.append(p)
            i += 1
    last = out[-1] if out else ""
    module = name.rsplit(".", 1)[0]
    if leaf == "seed_tokens":
        return "params", (*out, "seed_tokens"), "same"
    is_bn = module in batchnorms if batchnorms is not None else last.startswith("bn")
    if is_bn or leaf in _BN_STATS:
        if leaf not in _BN_LEAF:
            raise WeightsError(f"unknown BatchNorm entry {name!r}")
        coll, new = _BN_LEAF[leaf]
        return coll, (*out, new), "same"
    if last.startswith("norm") or last.startswith("bn"):
        if leaf not in _LN_LEAF:
            raise WeightsError(f"unknown LayerNorm entry {name!r}")
        return "params", (*out, _LN_LEAF[leaf]), "same"
    if leaf == "weight":
        return "params", (*out, "kernel"), "auto"
    if leaf == "bias":
        return "params", (*out, "bias"), "same"
    raise WeightsError(f"reference key {name!r} has no flax counterpart")


def _to_flax_layout(arr: np.ndarray, layout: str) -> np.ndarray:
    if layout == "auto":
        if arr.ndim == 4:
            return np.transpose(arr, (2, 3, 1, 0))  # OIHW -> HWIO
        if arr.ndim == 2:
            return arr.T  # [out, in] -> [in, out]
    return arr


def _one_line(e: BaseException, limit: int = 300) -> str:
    lines = str(e).strip().splitlines()
    msg = lines[0] if lines else ""
    msg = msg if len(msg) <= limit else msg[:limit] + "..."
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(8)
    except OSError as e:
        raise WeightsError(f"{path}: cannot be read ({e})") from e


def read_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Read reference weights as {name: float32 numpy}, 'matcher.' prefix stripped."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"weights file not found: {path}")
    head = _head(path)
    if path.suffix == ".npz":
        if not head.startswith(b"PK"):
            raise WeightsError(f"{path}: not an .npz file (an .npz is a zip archive; it starts with {head[:8]!r})")
        try:
            with np.load(path) as z:
                if not isinstance(z, np.lib.npyio.NpzFile):
                    raise ValueError("a single .npy array, not an .npz archive")
                sd = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, AttributeError, TypeError) as e:
            raise WeightsError(f"{path}: not a readable .npz archive of reference weights: {_one_line(e)}") from e
    elif path.suffix in (".ckpt", ".pth", ".pt"):
        try:
            import torch
        except ImportError:
            raise ImportError(
                f"reading {path.name} needs torch: pip install 'topicfm-jax[torch]' (or convert it to .npz "
                "elsewhere with the reference names)"
            ) from None
        if not (head.startswith(b"PK") or head.startswith(b"\x80")):  # zip (torch >= 1.6) or a pickle
            raise WeightsError(f"{path}: not a PyTorch checkpoint (neither a zip archive nor a pickle; "
                               f"it starts with {head[:8]!r})")
        try:
            with warnings.catch_warnings():  # torch warns about the protocol of a pickle it then rejects
                warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
                obj = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - pickle, zip and torch errors for a damaged or foreign file
            if type(e).__name__ == "UnpicklingError":  # torch's message suggests weights_only=False: not here
                raise WeightsError(f"{path}: not a readable PyTorch checkpoint: damaged, or it holds objects "
                                   "other than tensors and plain containers (torch.load, weights_only=True)") from e
            raise WeightsError(f"{path}: not a readable PyTorch checkpoint (torch.load failed): {_one_line(e)}") from e
        if isinstance(obj, dict) and "state_dict" in obj:
            obj = obj["state_dict"]
        if not isinstance(obj, dict):
            raise WeightsError(f"{path}: expected a state dict (or a dict with 'state_dict'), got {type(obj).__name__}")
        sd = {k: v.detach().cpu().numpy() for k, v in obj.items() if hasattr(v, "detach")}
    else:
        raise WeightsError(f"{path}: unsupported weights format {path.suffix!r}; use .ckpt, .pth or .npz")
    out = {}
    for k, v in sd.items():
        k = k[len("matcher."):] if k.startswith("matcher.") else k
        if _IGNORED.search(k):
            continue
        out[k] = np.asarray(v)
    return out


# per generation: (stem conv, coarse module, list of the augmenting layers)
_NAMES = {"aaai23": ("backbone.conv1.weight", "loftr_coarse", "topic_transformers"),
          "plus": ("backbone.layer0.conv.weight", "coarse_net", "feat_aug")}


def generation_of(sd) -> str | None:
    """'plus' for TopicFM+ weights (`coarse_net.*`, `fine_net.*`, `backbone.layer0`), 'aaai23' for AAAI-23
    ones (`loftr_coarse.*`, `loftr_fine.*`, `backbone.conv1`), None when neither shows."""
    if any(k.startswith(("coarse_net.", "fine_net.", "backbone.layer0.")) for k in sd):
        return "plus"
    if any(k.startswith(("loftr_coarse.", "loftr_fine.", "backbone.conv1.")) for k in sd):
        return "aaai23"
    return None


def _count(sd, pattern: str) -> int | None:
    found = {int(m.group(1)) for k in sd if (m := re.match(pattern, k))}
    return max(found) + 1 if found else None


def config_from_state_dict(sd: dict[str, np.ndarray]) -> dict[str, object]:
    """The config fields that the weights determine (for mismatch messages)."""
    got: dict[str, object] = {}
    gen = generation_of(sd)
    if gen is None:
        return got
    got["generation"] = gen
    stem, coarse, aug = _NAMES[gen]
    if stem in sd:
        got["backbone.initial_dim"] = int(sd[stem].shape[0])
    dims = [sd.get(f"backbone.layer{i}.0.conv.weight") for i in range(1, 5)]
    if all(d is not None for d in dims):
        got["backbone.block_dims"] = tuple(int(d.shape[0]) for d in dims)
    if f"{coarse}.seed_tokens" in sd:
        k, c = sd[f"{coarse}.seed_tokens"].shape
        got["coarse.n_topics"], got["coarse.d_model"] = int(k), int(c)
    if (n := _count(sd, rf"{coarse}\.layers\.(\d+)\.")) is not None:
        got["coarse.n_seed_layers"] = n
    if (n := _count(sd, rf"{coarse}\.{aug}\.(\d+)\.")) is not None:
        got["coarse.n_topic_transformers"] = n // 2
    if gen == "aaai23" and "loftr_fine.layers.0.q_proj.weight" in sd:
        got["fine.d_model"] = int(sd["loftr_fine.layers.0.q_proj.weight"].shape[0])
    if gen == "plus":
        if "fine_net.encoder_layers.0.mlp2.0.weight" in sd:
            got["fine.d_model"] = int(sd["fine_net.encoder_layers.0.mlp2.0.weight"].shape[0])
        if "fine_net.detector.0.mlp1.0.weight" in sd:  # the detector's token MLP is over window 0
            ww = int(sd["fine_net.detector.0.mlp1.0.weight"].shape[0])
            got["fine.window"] = int(round(ww**0.5))
        if (n := _count(sd, r"fine_net\.encoder_layers\.(\d+)\.")) is not None:
            got["fine.n_mixer_blocks"] = n
    return got


def _config_mismatches(cfg: ModelConfig, sd) -> list[str]:
    want = {
        "generation": cfg.generation,
        "backbone.initial_dim": cfg.backbone.initial_dim,
        "backbone.block_dims": tuple(cfg.backbone.block_dims),
        "coarse.n_topics": cfg.coarse.n_topics,
        "coarse.d_model": cfg.coarse.d_model,
        "coarse.n_seed_layers": cfg.coarse.n_seed_layers,
        "coarse.n_topic_transformers": cfg.coarse.n_topic_transformers,
        "fine.d_model": cfg.fine.d_model,
        "fine.window": cfg.fine.window,
        "fine.n_mixer_blocks": cfg.fine.n_mixer_blocks,
    }
    got = config_from_state_dict(sd)
    bad = [f"{k}: config says {want[k]!r}, weights have {v!r}" for k, v in got.items() if want[k] != v]
    if got.get("generation", cfg.generation) != cfg.generation:  # the names differ: say which preset fits
        hint = ("a TopicFM+ preset (fast, plus, ...)" if got["generation"] == "plus"
                else "an AAAI-23 preset (outdoor, indoor, ...)")
        bad = bad[:1] + [f"(TopicFM+ weights are named coarse_net/fine_net, AAAI-23 ones loftr_coarse/loftr_fine: "
                         f"use {hint} or --reference-config)"] + bad[1:]
    return bad


def convert_state_dict(sd: dict[str, np.ndarray], cfg: ModelConfig, source: str = "weights") -> dict:
    """Strict conversion: every reference key used once, every flax leaf filled, shapes checked."""
    expected = expected_shapes(cfg)
    problems: list[str] = []
    mism = _config_mismatches(cfg, sd)
    filled: dict[tuple[str, ...], np.ndarray] = {}
    unexpected, wrong = [], []
    bns = batchnorm_modules(sd)
    for name, arr in sorted(sd.items()):
        try:
            coll, path, layout = translate(name, bns)
        except WeightsError as e:
            unexpected.append(f"{name} ({e})")
            continue
        key = (coll, *path)
        if key not in expected:
            unexpected.append(f"{name} {tuple(arr.shape)}")
            continue
        val = _to_flax_layout(np.asarray(arr, np.float32), layout)
        if tuple(val.shape) != expected[key]:
            wrong.append(f"{name}: weights {tuple(arr.shape)} -> flax {tuple(val.shape)}, model expects "
                         f"{expected[key]} at {'/'.join(key)}")
            continue
        if key in filled:
            unexpected.append(f"{name} (duplicate for {'/'.join(key)})")
            continue
        filled[key] = val
    missing = sorted("/".join(k) for k in expected if k not in filled)
    if mism:
        problems.append("config and weights disagree:\n    " + "\n    ".join(mism))
    if missing:
        problems.append(f"{len(missing)} model variables not in the weights: " + ", ".join(missing[:12])
                        + (" ..." if len(missing) > 12 else ""))
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys in the weights: " + ", ".join(unexpected[:12])
                        + (" ..." if len(unexpected) > 12 else ""))
    if wrong:
        problems.append(f"{len(wrong)} shape mismatches:\n    " + "\n    ".join(wrong[:12]))
    if problems:
        raise WeightsError(f"{source} do not fit the config:\n  " + "\n  ".join(problems))
    return traverse_util.unflatten_dict(filled)


def load_reference_weights(path: str | Path, cfg: ModelConfig) -> dict:
    """`.ckpt` / `.pth` / `.npz` with the reference's parameter names -> flax variables."""
    return convert_state_dict(read_state_dict(path), cfg, source=str(path))


def reference_name(collection: str, path: tuple[str, ...]) -> str:
    """Inverse of `translate`: flax (collection, path) -> reference state-dict key."""
    *mods, leaf = path
    out: list[str] = []
    for i, p in enumerate(mods):
        if m := re.fullmatch(r"(\w+?)_(\d+)", p):  # a list entry: layer1_0, layers_3, feat_aug_1, mlp1_2, ...
            out += [m.group(1), m.group(2)]
        elif p == "block" and i and mods[i - 1].endswith("_outconv2"):
            out.append("0")
        elif p == "conv" and i and mods[i - 1].endswith("_outconv2"):
            out.append("1")
        else:
            out.append(p)
    if leaf == "seed_tokens":
        name = "seed_tokens"
    elif collection == "batch_stats":
        name = {"mean": "running_mean", "var": "running_var"}[leaf]
    elif leaf in ("kernel", "scale"):
        name = "weight"
    else:
        name = leaf
    return ".".join([*out, name])


def to_reference_state_dict(variables) -> dict[str, np.ndarray]:
    """flax variables -> {reference name: array in the reference layout} (export, and tests)."""
    sd = {}
    for key, val in traverse_util.flatten_dict(variables).items():
        coll, path = key[0], key[1:]
        arr = np.asarray(val, np.float32)
        if path[-1] == "kernel":
            arr = np.transpose(arr, (3, 2, 0, 1)) if arr.ndim == 4 else arr.T
        sd[reference_name(coll, path)] = arr
    return sd
