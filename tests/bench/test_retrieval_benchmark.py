"""benchmarks/retrieval.py's ground truth and scores, without the network: covisibility from ground-truth
cameras (views that overlap, not views of one scene), precision and recall of a ranking."""

import numpy as np
from conftest import require_pycolmap, require_shared

from benchmarks import retrieval


def test_covisibility_from_ground_truth_cameras():
    require_pycolmap()
    from topicfm_jax.sfm.mapping.colmap import read_model

    co = retrieval.covisible(read_model(require_shared("data", "multiview", "herz_jesu_p8", "gt")))
    assert len(co) == 8 and all(n not in others for n, others in co.items())
    assert all(b in co[a] for a in co for b in co[a])  # symmetric
    assert sum(map(len, co.values())) // 2 >= 20  # a facade seen by every camera: most pairs overlap
    p = retrieval.axes_point(np.array([[0.0, 0, 0], [2.0, 0, 0]]), np.array([[0.6, 0, 0.8], [-0.6, 0, 0.8]]))
    np.testing.assert_allclose(p, [1.0, 0.0, 4 / 3], atol=1e-9)  # where the two axes cross


def test_precision_and_recall_of_a_ranking():
    names = ["scene/s/a", "scene/s/b", "scene/s/c", "distractors/x", "distractors/y"]
    a, b, c = names[:3]
    truth = {a: {b, c}, b: {a, c}, c: {a, b}}
    desc = np.array([[1.0, 0.0, 0.1], [0.9, 0.1, 0.0], [0.95, 0.0, 0.05], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    s = retrieval.ranking_scores(names, desc, truth, 2)
    assert (s["precision"], s["recall"], s["same_scene"]) == (1.0, 1.0, 1.0)  # the distractors are not scored
    s = retrieval.ranking_scores(names, desc, truth, 4)
    assert s["precision"] == 0.5 and s["recall"] == 1.0 and s["best_precision"] == 0.5
    assert s["per_scene"] == {"s": 0.5}
    assert retrieval.ranking_seconds(300, 16) > 0  # it runs (the benchmark prints the 10,000-image time)
