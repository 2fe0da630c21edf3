"""Serialise the jitted matcher for one size bucket with `jax.export`; run it with no model code.

    blob = export_matcher(variables, cfg, shape0=(480, 640), shape1=(480, 640), batch=1)
    save_exported("topicfm_480x640.jaxexp", blob)     # refuses an existing file unless overwrite=True
    run = load_exported("topicfm_480x640.jaxexp")     # jax + numpy only, no topicfm_jax.models
    out = run(image0, image1)                          # dict of numpy arrays, see OUTPUT_KEYS

Choice: the weights are baked into the module as constants, so one file is the whole model for
that bucket (outdoor: ~47 MB, small: ~3 MB); there is no second file to keep next to it.
Inputs are network-ready: image0 [B, H0, W0], image1 [B, H1, W1] float32 in [0, 1] at exactly
the exported shapes, optional padding masks [B, H/8, W/8] bool (True = real cell; default all
real). Images smaller than the bucket (real H, W multiples of 16) are zero-padded at the
bottom/right, the mask marking the real cells, as `Matcher` does; the backbone ignores the padding.
Keypoints come back in the padded network input's pixels (scale them to your original image yourself).

The work split depends on the backend (`chunks.resolve_execution`: cache-sized passes on CPU, one
pass on GPU/TPU), so it is chosen for the platforms exported for, not the one exporting: an export for
('cuda',) made on a CPU machine has the GPU's split; one for ('cpu', 'cuda') holds both
(`lax.platform_dependent`) and each platform runs its own. The file records what it holds: it is a
one-line JSON header (`ExportedMatcher.metadata`: platforms, the work split per platform, the
precision policy, compute dtype, shapes, the network config) after a magic line, then the
`jax.export` bytes. Files without the header (raw `Exported.serialize()` bytes) load too.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

COARSE_STRIDE = 8
OUTPUT_KEYS = (
    "keypoints0", "keypoints1", "confidence", "valid", "i_ids", "j_ids", "expec_f",
    "topic_map0", "topic_map1", "covisible_topics", "covisible_probs",
)


MAGIC = b"TOPICFM-JAX EXPORT\n"
FORMAT = 1


class ExportError(ValueError):
    """A file that is not an exported matcher, or inputs that do not fit it (names expected vs actual)."""


def export_matcher(variables, cfg, shape0: tuple[int, int], shape1: tuple[int, int], batch: int = 1,
                   platforms: tuple[str, ...] | None = None) -> bytes:
    """Serialised `jax.export.Exported` of the matcher for one bucket, weights as constants.

    shape0/1: (H, W) multiples of 16; batch: B; platforms: e.g. ('cpu', 'cuda') (default: the
    current backend). cfg.compute_dtype, cfg.precision and cfg.match (threshold, buffer size) are baked
    in too; the work split is each platform's (`chunks.resolve_execution`), recorded in the header, and so
    is whether `fast` makes the backbone's convolutions bf16 GEMMs there (`precision.resolve_cpu_bf16`:
    on a CPU platform as this machine's CPU decides, or as cfg.cpu_bf16 says; never on an accelerator).
    """
    from topicfm_jax.inference.network import network_config, network_fn, network_specs
    from topicfm_jax.inference.variables import prepare_variables
    from topicfm_jax.precision import resolve_cpu_bf16
    from topicfm_jax.utils.chunks import execution_settings, platform_kind, resolve_execution

    platforms = tuple(platforms) if platforms else (jax.export.default_export_platform(),)
    v = prepare_variables(cfg, variables)
    kinds = {platform_kind(p) for p in platforms}
    resolved = {kind: resolve_cpu_bf16(resolve_execution(cfg, kind), kind) for kind in kinds}
    nets = {kind: network_fn(c) for kind, c in resolved.items()}

    def outputs(net):
        def run(v, image0, image1, mask0, mask1):
            out = net(v, image0, image1, mask0, mask1)
            return {k: getattr(out, k) for k in OUTPUT_KEYS}

        return run

    def matcher(image0, image1, mask0, mask1):
        args = (v, image0, image1, mask0, mask1)
        if len(nets) == 1:
            return outputs(*nets.values())(*args)
        return jax.lax.platform_dependent(*args, cpu=outputs(nets["cpu"]), default=outputs(nets["accelerator"]))

    specs = network_specs(batch, tuple(shape0), tuple(shape1))
    exp = jax.export.export(jax.jit(matcher), platforms=platforms)(*specs)
    _need_flatbuffers()
    meta = dict(format=FORMAT, platforms=list(platforms), batch=int(batch), shape0=list(shape0), shape1=list(shape1),
                precision=cfg.precision, compute_dtype=cfg.compute_dtype, jax=jax.__version__,
                execution={p: execution_settings(cfg, p) for p in platforms},
                cpu_bf16={p: resolved[platform_kind(p)].cpu_bf16 and cfg.precision == "fast" for p in platforms},
                config=network_config(cfg).to_dict())
    return MAGIC + json.dumps(meta).encode() + b"\n" + bytes(exp.serialize())


def save_exported(path: str | Path, blob: bytes, *, overwrite: bool = False) -> Path:
    """Write `export_matcher`'s bytes to `path` whole or not at all (a temporary sibling, then a rename).

    An existing `path` is refused (FileExistsError) unless `overwrite`; it is replaced only once the
    new file is complete, so a crash leaves the old file (or none) and no partial one.
    """
    import os
    import tempfile

    path = Path(path).resolve()
    if path.is_dir():
        raise ExportError(f"{path} is a folder: give the path of the file to write")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists: refusing to replace it; choose another name, or pass overwrite=True")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        u = os.umask(0)
        os.umask(u)
        os.chmod(tmp, 0o666 & ~u)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def split_header(blob: bytes) -> tuple[dict, bytes]:
    """An export file's bytes -> (its header, {} for a raw `jax.export` file; the `jax.export` bytes)."""
    if not blob.startswith(MAGIC):
        return {}, blob
    end = blob.index(b"\n", len(MAGIC))
    return json.loads(blob[len(MAGIC):end]), blob[end + 1:]


def _need_flatbuffers() -> None:
    try:
        import flatbuffers  # noqa: F401
    except ImportError:
        raise ExportError("jax.export (de)serialisation needs the 'flatbuffers' package: "
                          "pip install flatbuffers") from None


class ExportedMatcher:
    """A deserialised matcher: `run(image0, image1, mask0=None, mask1=None) -> dict[str, np.ndarray]`.

    `metadata`: the file's header (see the module docstring; {} for a raw `jax.export` file).
    """

    def __init__(self, exported: jax.export.Exported, source: str = "exported matcher", metadata: dict | None = None):
        avals = exported.in_avals
        if len(avals) != 4 or len(avals[0].shape) != 3:
            raise ExportError(f"{source}: not an exported TopicFM matcher (inputs {[a.shape for a in avals]})")
        self.exported, self.source, self.metadata = exported, source, dict(metadata or {})
        self.batch = int(avals[0].shape[0])
        self.shape0 = tuple(int(x) for x in avals[0].shape[1:])
        self.shape1 = tuple(int(x) for x in avals[1].shape[1:])
        from topicfm_jax.utils.conv_library import compiler_options

        # compiled here, so the convolutions take this backend's default library (Eigen on CPU)
        self._call = jax.jit(exported.call, compiler_options=compiler_options(None))

    def _check(self, x, shape, dtype, name):
        a = np.asarray(x)
        if a.ndim == len(shape) - 1 and self.batch == 1:
            a = a[None]
        if a.shape != shape:
            raise ExportError(f"{self.source}: {name} must be {shape} (exported bucket), got {a.shape}; "
                              "pad smaller images at the bottom/right and pass a mask, or export another bucket")
        return a.astype(dtype)

    def __call__(self, image0, image1, mask0=None, mask1=None) -> dict[str, np.ndarray]:
        b, (h0, w0), (h1, w1) = self.batch, self.shape0, self.shape1
        ms0, ms1 = (b, h0 // COARSE_STRIDE, w0 // COARSE_STRIDE), (b, h1 // COARSE_STRIDE, w1 // COARSE_STRIDE)
        im0 = self._check(image0, (b, h0, w0), np.float32, "image0")
        im1 = self._check(image1, (b, h1, w1), np.float32, "image1")
        m0 = np.ones(ms0, bool) if mask0 is None else self._check(mask0, ms0, bool, "mask0")
        m1 = np.ones(ms1, bool) if mask1 is None else self._check(mask1, ms1, bool, "mask1")
        out = self._call(im0, im1, m0, m1)
        return {k: np.asarray(v) for k, v in out.items()}


def load_exported(path: str | Path) -> ExportedMatcher:
    """Read a file written from `export_matcher`'s bytes. Needs jax and numpy only."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"exported matcher not found: {path}")
    _need_flatbuffers()
    try:
        meta, blob = split_header(path.read_bytes())
        exp = jax.export.deserialize(bytearray(blob))
    except Exception as e:  # noqa: BLE001 - flatbuffer / version / header errors come in many types
        raise ExportError(f"{path}: cannot deserialise (not a jax.export file, or from another jax): {e}") from e
    return ExportedMatcher(exp, str(path), meta)


__all__ = ["export_matcher", "save_exported", "load_exported", "split_header", "ExportedMatcher", "ExportError",
           "OUTPUT_KEYS", "MAGIC"]
