"""Evaluation methods: the TopicFM wrapper, its loader, and building the methods named by --methods
(TopicFM, OpenCV SIFT and ORB from `evaluation.baselines`, XFeat from `evaluation.xfeat`).

A method is a callable `method(image0, image1) -> dict` (see `evaluation.baselines`): keypoints0/1
[N, 2] float32 in the pixels of the images passed in and confidence [N] float32 sorted descending.
"""

from __future__ import annotations

import numpy as np

from topicfm_jax.evaluation import baselines
from topicfm_jax.evaluation.baselines import Method
from topicfm_jax.evaluation.xfeat import XFEAT_METHODS  # the module imports torch only when a method is built

METHOD_NAMES = ("topicfm", "sift", "orb", *XFEAT_METHODS)


def topicfm_method(matcher, scale_factors=None) -> Method:
    """Wrap a `topicfm_jax.inference.matcher.Matcher` as a method (the caller sets its resize rule).

    scale_factors: None, the plain match; else a scale search over these relative factors
    (`Matcher.match_scales`, the candidate with the most F inliers; the evaluation still runs its own
    robust estimate on the returned matches). Besides the three arrays the dict carries
    topic_map0/1 [h, w] and covisible_topics [K_co] when the matcher returns them (for
    `viz.draw_topics`)."""

    def match(image0: np.ndarray, image1: np.ndarray) -> dict:
        if scale_factors is None:
            res = matcher(image0, image1)
        else:
            res = matcher.match_scales(image0, image1, scale_factors, ransac=None)
        conf = np.asarray(res.confidence, dtype=np.float32).reshape(-1)
        k0 = np.asarray(res.keypoints0, dtype=np.float32).reshape(-1, 2)
        k1 = np.asarray(res.keypoints1, dtype=np.float32).reshape(-1, 2)
        if not (len(k0) == len(k1) == len(conf)):
            raise ValueError(
                f"matcher returned {len(k0)} keypoints0, {len(k1)} keypoints1 and {len(conf)} confidences"
            )
        order = np.argsort(-conf, kind="stable")
        out = {"keypoints0": k0[order], "keypoints1": k1[order], "confidence": conf[order]}
        for key in ("topic_map0", "topic_map1", "covisible_topics"):  # for the topic pictures
            if getattr(res, key, None) is not None:
                out[key] = np.asarray(getattr(res, key))
        return out

    match.__name__ = "topicfm"
    return match


def load_topicfm(weights: str | None = None, random_preset: str | None = None, seed: int = 0,
                 precision: str | None = None):
    """Build a Matcher (lazy import of topicfm_jax.inference.matcher) with resize 'none': the evaluation applies
    the protocol resize itself and the matcher only pads to its network multiple. `precision`: the precision
    policy ('exact', 'fast'; None: the model's own)."""
    from topicfm_jax.config import ResizeConfig
    from topicfm_jax.inference.matcher import Matcher

    if random_preset is not None:
        m = Matcher.random(random_preset, seed=seed)
    elif weights is not None:
        m = Matcher.from_checkpoint(weights)
    else:
        raise ValueError("load_topicfm: give a weights directory or a random preset")
    if precision is not None:
        m = m.with_precision(precision)
    return m.with_resize(ResizeConfig("none", 0))


def build_methods(names: str, weights: str | None = None, random_preset: str | None = None,
                  seed: int = 0, scale_factors=None,
                  precision: str | None = None) -> tuple[dict[str, Method], dict[str, str]]:
    """{label: method} and {label: description} for a comma list of method names, in its order.

    topicfm needs `weights` (a checkpoint folder) unless `random_preset` names a preset for random
    weights (label topicfm[RANDOM-<preset>], a smoke test only). scale_factors (a tuple, or None):
    topicfm with scale search over them, label topicfm[scales 1,0.5,2]. xfeat, xfeat_lg, xfeat_star: the
    learned baseline (`evaluation.xfeat`, the `.[baselines]` extra; without it `build_xfeat_method` prints one line
    naming the extra and exits 2). `precision`: topicfm's precision policy (None: the model's; 'fast' is named
    in its description, its label stays topicfm). Unknown names -> SystemExit."""
    if scale_factors is not None:
        from topicfm_jax.inference.scale_search import check_factors

        scale_factors = check_factors(scale_factors)
    methods, about = {}, {}
    for name in [m.strip() for m in names.split(",") if m.strip()]:
        if name == "sift":
            methods["sift"] = baselines.sift_method()
            about["sift"] = f"OpenCV SIFT, Lowe ratio {baselines.SIFT_RATIO}, confidence 1 - d1/d2"
        elif name == "orb":
            methods["orb"] = baselines.orb_method()
            about["orb"] = (f"OpenCV ORB ({baselines.ORB_FEATURES} kpts), mutual NN Hamming, "
                            "confidence 1 - d/256")
        elif name == "topicfm":
            if random_preset is not None:
                label = f"topicfm[RANDOM-{random_preset}]"
                matcher = load_topicfm(random_preset=random_preset, seed=seed, precision=precision)
                desc = (f"TopicFM with RANDOM weights (preset {random_preset}, seed {seed}): "
                        "NOT a trained model, numbers are meaningless except as a smoke test")
            else:
                if not weights:
                    raise SystemExit("method topicfm needs --weights DIR (or --random-weights --preset NAME)")
                label = "topicfm"
                matcher = load_topicfm(weights=weights, precision=precision)
                desc = f"TopicFM, weights {weights}"
            if precision is not None:
                desc += f", precision {precision}"
            if scale_factors is not None:
                label += "[scales " + ",".join(f"{f:g}" for f in scale_factors) + "]"
                desc += "; scale search: one match per relative factor, the most F inliers wins"
            methods[label] = topicfm_method(matcher, scale_factors)
            about[label] = desc
        elif name in XFEAT_METHODS:
            methods[name], about[name] = build_xfeat_method(name)
        else:
            raise SystemExit(f"unknown method {name!r}; choose from {', '.join(METHOD_NAMES)}")
    return methods, about


def build_xfeat_method(name: str) -> tuple[Method, str]:
    """(method, description) of an XFeat method; without the `.[baselines]` extra one line on stderr, exit 2."""
    import sys

    from topicfm_jax.evaluation import xfeat
    from topicfm_jax.sfm.errors import MissingExtraError

    try:
        return xfeat.xfeat_method(name), xfeat.DESCRIPTIONS[name]
    except MissingExtraError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
