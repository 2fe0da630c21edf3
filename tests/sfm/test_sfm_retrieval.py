"""Retrieval for unordered collections (sfm.retrieval): global descriptors from TopicFM's features in hloc's
global-feats.h5 layout, the chunked ranking, and `topicfm-jax pairs --retrieval K`."""

import contextlib
import io
import types

import h5py
import numpy as np
import pytest
from sfm_scene import make_scene

from topicfm_jax.cli.main import main as cli
from topicfm_jax.config import ResizeConfig
from topicfm_jax.sfm.errors import SfmInputError
from topicfm_jax.sfm.pairs.lists import read_pairs
from topicfm_jax.sfm.retrieval import ranking
from topicfm_jax.sfm.retrieval.descriptors import (
    DATASET,
    KINDS,
    DescriptorFile,
    global_descriptor,
    read_global_features,
    topic_histogram,
)
from topicfm_jax.sfm.retrieval.retrieve import describe_images, retrieve


def test_top_k_is_the_brute_force_ranking_across_chunks(monkeypatch):
    rng = np.random.default_rng(0)
    db = ranking.centred(rng.normal(size=(50, 8)))
    monkeypatch.setattr(ranking, "CHUNK", 7)  # several chunks, the last one short
    idx, sim = ranking.top_k(db, db, 5, exclude_self=True)
    full = db @ db.T
    np.fill_diagonal(full, -np.inf)
    np.testing.assert_array_equal(idx, np.argsort(-full, axis=1, kind="stable")[:, :5])
    np.testing.assert_allclose(sim, np.take_along_axis(full, idx, 1), rtol=1e-6)
    assert (np.diff(sim, axis=1) <= 0).all() and (idx != np.arange(50)[:, None]).all()
    assert ranking.top_k(db[:3], db[:3], 10, exclude_self=True)[0].shape == (3, 2)  # at most N - 1


def test_retrieval_pairs_are_each_images_nearest_once():
    # two groups of look-alike images: each image's nearest are its own group's
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(2, 16))
    desc = np.concatenate([c + 0.05 * rng.normal(size=(4, 16)) for c in centres])
    names = [f"a{k}" for k in range(4)] + [f"b{k}" for k in range(4)]
    pairs = ranking.retrieval_pairs(names, desc, 3)
    assert len(pairs) == len(set(pairs)) == 12 and all(a[0] == b[0] for a, b in pairs)
    assert all(names.index(a) < names.index(b) for a, b in pairs)
    q = ranking.query_pairs(["a0"], desc[:1], names[4:], desc[4:], 2)
    assert len(q) == 2 and all(p[0] == "a0" and p[1].startswith("b") for p in q)


class Feats:
    def __init__(self, cells):
        self.feat_c = cells[None, :, None, :]  # [1, N, 1, C]
        self.mask = np.ones((cells.shape[0], 1), bool)
        self.nbytes = cells.nbytes


def test_descriptor_kinds_and_the_topic_histogram():
    seeds = np.eye(3, 4, dtype=np.float32) * 10  # three topics along the first three axes
    cells = np.zeros((6, 4), np.float32)
    cells[:4, 0], cells[4:, 1] = 1.0, 1.0  # two thirds topic 0, one third topic 1
    h = topic_histogram(cells, seeds, scaled=False)
    assert h.shape == (3,) and np.isclose(np.linalg.norm(h), 1) and h[0] > h[1] > h[2]
    sizes = {k: global_descriptor(Feats(cells), seeds, False, k).shape for k in KINDS}
    assert sizes == {"mean": (4,), "topics": (3,), "mean+topics": (7,)}
    with pytest.raises(SfmInputError, match="--descriptor"):
        global_descriptor(Feats(cells), seeds, False, "netvlad")


def fake_matcher():
    m = types.SimpleNamespace(calls=[], cfg=types.SimpleNamespace(generation="aaai23", resize=ResizeConfig()))
    m.variables = {"params": {"loftr_coarse": {"seed_tokens": np.eye(3, 4, dtype=np.float32)}}}

    def extract(image, name):
        m.calls.append(name)
        return Feats(np.random.default_rng(len(name) + int(name[-5])).normal(size=(6, 4)).astype(np.float32))

    m.extract = extract
    return m


def test_descriptors_in_hlocs_layout_are_kept_and_reused(tmp_path):
    import cv2

    (tmp_path / "sub").mkdir()
    names = ["a0.png", "sub/b1.png", "c2.png"]
    for n in names:
        cv2.imwrite(str(tmp_path / n), np.zeros((16, 16), np.uint8))
    (tmp_path / "bad3.png").write_bytes(b"not an image")
    m, path = fake_matcher(), tmp_path / "global-feats.h5"
    done, desc = describe_images(m, tmp_path, names + ["bad3.png"], path, "w", progress=False)
    assert done == names and desc.shape == (3, 7) and sorted(m.calls) == sorted(names)  # bad3.png: unreadable
    with h5py.File(path) as f:  # hloc's layout: a group per image (nested for folders), "global_descriptor"
        np.testing.assert_array_equal(f["sub"]["b1.png"][DATASET][()], desc[1])
    np.testing.assert_array_equal(read_global_features(path, names), desc)
    m.calls.clear()
    pairs = retrieve(m, tmp_path, names, 1, path, "w", progress=False)
    assert m.calls == [] and 1 <= len(pairs) <= 3  # read back, no backbone pass
    with pytest.raises(SfmInputError, match="other settings"):
        DescriptorFile(path, "mean")
    with pytest.raises(SfmInputError, match="--retrieval"):
        retrieve(m, tmp_path, names, 0, path, "w", progress=False)


@pytest.mark.slow  # the shipped network on 5 small images
def test_pairs_command_writes_an_hloc_pairs_file_and_global_features(tmp_path):
    scene = make_scene(tmp_path / "scene", n=5)
    out = tmp_path / "pairs.txt"
    with contextlib.redirect_stdout(io.StringIO()) as stdout:
        assert cli(["pairs", str(scene["images"]), str(out), "--retrieval", "2", "--no-progress"]) == 0
    pairs = read_pairs(out, known=set(scene["names"]))
    assert 5 <= len(pairs) <= 10 and len(set(map(frozenset, pairs))) == len(pairs)
    assert all(a != b for a, b in pairs) and {n for p in pairs for n in p} == set(scene["names"])
    desc = read_global_features(tmp_path / "global-feats.h5", scene["names"])
    assert desc.shape[0] == 5 and np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-5)
    assert f"{len(pairs)} pairs of 5 images" in stdout.getvalue()
