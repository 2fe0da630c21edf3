"""The interface every benchmark kind implements, and the settings its scoring reads.

A benchmark kind (`homography`, `pose`, `correspondences`: the manifest's "kind") says, in one class:
- `protocol(pair)`: how the pair's images are resized before matching and in which frame errors are
  computed;
- `score(pair, rs0, rs1, proto, matches, opts)`: the per-pair record fields of one method's matches
  (keypoints in the resized frames);
- `summarize(records)`: the kind's aggregate over the records of one method and one group;
- `table_rows`: (label, summary key, scale) rows of the text tables;
- `curves(dataset, records, method_names)`: the panels of curves_<kind>.png for one dataset;
- `caption(record)`: the score shown under an example picture.

`evaluation.registry` maps each kind to its instance; `evaluation.runner` and `evaluation.report` only
go through this interface.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from topicfm_jax import geometry as geo
from topicfm_jax import viz


@dataclass(frozen=True)
class Protocol:
    rule: str  # a utils.images.resize_shape rule (applied by geometry.protocol_resize)
    size: int
    frame: str  # where errors are computed: 'resized' or 'native'


NATIVE = Protocol("none", 0, "native")


@dataclass(frozen=True)
class EvalOptions:
    """Settings of a run that the image preparation and the solvers read (eval.py's flags)."""

    multiple: int = 16  # resized sides floored to this multiple (--multiple)
    max_size: int | None = None  # cap on the longer side after the protocol resize (--max-size)
    seed: int = 0  # cv2.setRNGSeed before every solver call (--seed)
    f_method: str = "magsac"  # fundamental-matrix estimator, a key of geometry.F_METHODS (--f-method)
    n_examples: int = 6  # example pairs in match_grid.png (--n-examples)


TableRow = tuple[str, str, float]  # (label, summary key, scale applied before printing)
Curves = dict[str, tuple[np.ndarray, np.ndarray]]  # {method: (x, y)}


class Benchmark:
    """Base of the benchmark kinds. Subclasses set the class attributes and implement protocol, score
    and summarize; the cumulative error curve and the caption come from `error_key` and its labels."""

    kind: str = ""
    description: str = ""  # the kind's protocol in eval.py --help (a '- kind (...): ...' item)
    error_key: str = ""  # the per-pair error behind the curves and captions (inf for a failure)
    error_keys: tuple[str, ...] = ()  # record fields that are inf for a failure (null in JSON)
    table_rows: tuple[TableRow, ...] = ()
    curve_title: str = ""  # title of the cumulative curve of error_key, after "<dataset>: "
    curve_max: int = 10  # its x axis: 1..curve_max
    curve_ncols: int = 3  # panels per row in curves_<kind>.png
    caption_label: str = ""  # e.g. "corner err"
    caption_unit: str = ""  # e.g. "px"

    def protocol(self, pair) -> Protocol:
        raise NotImplementedError

    def score(self, pair, rs0: geo.Resize, rs1: geo.Resize, proto: Protocol, matches: dict,
              opts: EvalOptions) -> dict:
        raise NotImplementedError

    def summarize(self, records: Sequence[dict]) -> dict:
        raise NotImplementedError

    def curves(self, dataset: str, records: Sequence[dict], method_names: Sequence[str]) -> dict[str, Curves]:
        """{panel title: {method: (x, y)}}: the share of pairs with error_key <= x."""
        x = np.arange(1, self.curve_max + 1)
        return {f"{dataset}: {self.curve_title}": {
            m: viz.cumulative_curve([r[self.error_key] for r in records if r["method"] == m], x)
            for m in method_names}}

    def caption(self, record: dict) -> str:
        return f"{self.caption_label} {record[self.error_key]:.2f}{self.caption_unit}"

    def __repr__(self) -> str:
        return f"<benchmark {self.kind}>"


def failures(errors: Sequence[float]) -> int:
    """Number of failed estimates (infinite errors)."""
    return int(np.sum(np.isinf(np.asarray(errors, dtype=np.float64))))
