"""The compiled neighbour search of the local fits (compiled.kernel.Neighbours) against scipy's
cKDTree, and the segmentation with either."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from plugin.core.planes import segment
from plugin.core.planes.match import extract_planes

from .test_planes import make_strips

numba = pytest.importorskip("numba")


@pytest.fixture(scope="module")
def search():
    from plugin.core.compiled import kernel

    kernel.shift_points()       # loads the kernels
    return kernel.neighbours("numba", 10 ** 6)


def _clouds():
    rng = np.random.default_rng(4)
    uniform = np.column_stack([rng.uniform(0, 300, 20000), rng.uniform(0, 90, 20000), rng.normal(0, 2, 20000)])
    # a diagonal strip (an empty box around it), points in millimetres with duplicates, a wall
    u = rng.uniform(0, 1, 15000)
    diagonal = np.column_stack([400 * u + rng.normal(0, 8, u.size), 300 * u + rng.normal(0, 8, u.size),
                                rng.normal(0, 1, u.size)])
    mm = np.round(rng.uniform(0, 40, (6000, 3)) * [1, 1, 0.05], 3)
    mm = np.vstack([mm, mm[:500]])
    wall = np.column_stack([rng.uniform(0, 30, 4000), np.full(4000, 5.0) + rng.normal(0, 0.01, 4000),
                            rng.uniform(0, 12, 4000)])
    wall = np.vstack([wall, np.column_stack([rng.uniform(0, 30, 3000), rng.uniform(0, 30, 3000), np.zeros(3000)])])
    line = np.column_stack([np.zeros(3000), rng.uniform(0, 500, 3000), rng.normal(0, 0.1, 3000)])
    return {"uniform": uniform, "diagonal": diagonal, "millimetres": mm, "wall": wall, "line": line}


@pytest.mark.parametrize("name", sorted(_clouds()))
@pytest.mark.parametrize("k", [1, 2, 16, 40])
def test_compiled_neighbours_are_cKDTrees(search, name, k):
    """Each point first, then the k - 1 nearest by 3-D distance: cKDTree's distances, to the
    bit; the same points but where distances tie (cKDTree orders ties as it meets them)."""
    P = _clouds()[name]
    grid = search.index(P, k)
    assert grid is not None
    out = np.empty((P.shape[0], k), np.int32)
    for s in range(0, P.shape[0], 7000):            # in blocks, as the segmentation asks
        grid.query(s, min(s + 7000, P.shape[0]), out[s:s + 7000])
    dist, ref = cKDTree(P).query(P, k=k + 1)        # the (k + 1)-th: a tie at the k-th's distance
    ref, beyond = ref[:, :k], dist[:, k] ** 2
    assert (out[:, 0] == np.arange(P.shape[0])).all()
    d2 = ((P[out] - P[:, None, :]) ** 2).sum(axis=2)
    assert (np.diff(d2[:, 1:], axis=1) >= 0).all()
    ref_d2 = ((P[ref] - P[:, None, :]) ** 2).sum(axis=2)
    # cKDTree may put a duplicate before the point itself: compare the others' distances
    np.testing.assert_allclose(np.sort(d2[:, 1:], axis=1), np.sort(ref_d2, axis=1)[:, 1:], rtol=1e-12, atol=1e-12)
    same = (out == ref).all(axis=1)
    _, inverse, copies = np.unique(P, axis=0, return_inverse=True, return_counts=True)
    tied = (np.array([np.unique(np.round(r, 12)).size < k for r in d2]) | (copies[inverse.ravel()] > 1)
            | np.isclose(beyond, d2[:, -1], rtol=1e-12, atol=1e-12))
    assert (same | tied).all()
    if name == "uniform":
        assert same.mean() > 0.999


def test_crowded_points_go_to_cKDTree(search):
    """Points stacked in few cells (a pole, a file of one position): no grid, cKDTree serves."""
    rng = np.random.default_rng(5)
    pole = np.column_stack([np.zeros(20000), np.zeros(20000), rng.uniform(0, 30, 20000)])
    pole[:50, :2] = rng.uniform(0, 100, (50, 2))
    assert search.index(pole, 16) is None
    with pytest.raises(ValueError, match="not finite"):
        search.index(np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0]]), 1)
    with pytest.raises(ValueError, match="1 <= k <= n"):
        search.index(np.zeros((3, 3)), 4)


def test_segmentation_with_either_search(monkeypatch):
    """The planes of a scene with the compiled search and with cKDTree: the same planes and
    members (the compiled one taken for every strip here, on threads for a lone strip)."""
    xyz, _faces, _truth = make_strips(seed=3, n_strips=2)
    used = []
    real = segment._StripSegmenter._compiled_neighbours

    def spy(self, k):
        used.append(real(self, k))
        return used[-1]

    monkeypatch.setattr(segment._StripSegmenter, "_compiled_neighbours", spy)
    results = {}
    for kernel in ("numba", "numpy"):
        monkeypatch.setattr(segment, "KNN_KERNEL", kernel)
        used.clear()
        results[kernel] = extract_planes(xyz)
        assert used == [kernel == "numba"] * 2
    a, b = results["numba"], results["numpy"]
    assert len(a) == len(b) > 10
    for pa, pb in zip(a, b):
        assert all(np.array_equal(ma, mb) for ma, mb in zip(pa.members, pb.members))
        np.testing.assert_allclose(pa.normal, pb.normal, atol=1e-12)


def test_a_lone_strip_searches_its_blocks_on_threads(monkeypatch):
    """A lone strip (knn_workers -1) has its blocks searched on the cores' threads: the same
    labels as cKDTree's, with progress through the blocks; a cancel stops the search."""
    from plugin.core.errors import Cancelled
    from plugin.core.planes.model import PlaneParams
    from plugin.core.progress import Progress

    class Said(Progress):
        def __init__(self, stop_at=None):
            super().__init__()
            self.said, self.stop_at = [], stop_at

        def report(self, fraction, message):
            self.said.append((fraction, message))

        def is_canceled(self):
            return self.stop_at is not None and len(self.said) >= self.stop_at

    xyz = make_strips(seed=5, n_strips=1)[0][0]
    monkeypatch.setattr(segment, "NB_BLOCK", 4096)
    labels, sinks = {}, {}
    for kernel in ("numba", "numpy"):
        monkeypatch.setattr(segment, "KNN_KERNEL", kernel)
        sinks[kernel] = Said()
        labels[kernel] = segment._StripSegmenter(xyz, None, PlaneParams(), sinks[kernel]).run()[0]
    assert np.array_equal(labels["numba"], labels["numpy"]) and labels["numba"].max() > 5
    steps = [f for f, msg in sinks["numba"].said if msg == "neighbours of the points"]
    assert len(steps) == -(-xyz.shape[0] // 4096) > 2 and steps == sorted(steps)
    assert steps[-1] == pytest.approx(0.3)
    monkeypatch.setattr(segment, "KNN_KERNEL", "numba")
    stop = Said(stop_at=2)
    with pytest.raises(Cancelled):
        segment._StripSegmenter(xyz, None, PlaneParams(), stop).run()
    assert len([1 for _f, msg in stop.said if msg == "neighbours of the points"]) == 2


@pytest.mark.parametrize("name", ["las/autzen_trim.las", "las/4_6_crop.las"])
def test_real_strips_segment_the_same_with_either_search(monkeypatch, name):
    """Real airborne points (PDAL's corpus, read in place; coordinates on a 0.01 grid, where
    distances tie more often): the same labels with the compiled search as with cKDTree."""
    import laspy

    from plugin.core.planes.model import PlaneParams
    from plugin.core.progress import NullProgress
    from tests.io.test_corpus import corpus_file

    las = laspy.read(corpus_file(name))
    xyz = np.column_stack([las.x, las.y, las.z]).astype(float)
    labels = {}
    for kernel in ("numba", "numpy"):
        monkeypatch.setattr(segment, "KNN_KERNEL", kernel)
        labels[kernel] = segment._StripSegmenter(xyz, None, PlaneParams(), NullProgress()).run()[0]
    assert labels["numba"].max() >= 10
    assert np.array_equal(labels["numba"], labels["numpy"])
