"""Dense and long strips: grid thinning at reading, streamed reads, the same planes at any
density, and calibrate's verdict on too few or too alike tie planes."""

import json

import numpy as np
import pytest

from plugin.core.io.thin import GridThinner


# --- thinning ----------------------------------------------------------------------------------
@pytest.mark.parametrize("spread", [20.0, 2000.0])      # dense chunk (owner table) and sparse (sorted)
def test_grid_thinner_keeps_one_point_per_occupied_column(spread):
    rng = np.random.default_rng(3)
    n = 50_000
    x, y = rng.uniform(0, spread, n), rng.uniform(0, spread / 4, n)
    z = 0.3 * x + rng.normal(0, 0.03, n)
    keep = GridThinner(0.5).select(x, y, z)
    assert np.all(np.diff(keep) > 0)
    cells = np.floor(np.column_stack([x, y]) / 0.5).astype(np.int64)
    assert np.unique(cells[keep], axis=0).shape[0] == keep.size == np.unique(cells, axis=0).shape[0]
    assert np.array_equal(GridThinner(0.0).select(x, y, z), np.arange(n))


@pytest.mark.parametrize("spread", [40_000, 4_000_000])     # owner table (two blocks) and sorted cells
def test_grid_thinner_on_raw_integers_keeps_what_it_keeps_of_the_coordinates(spread):
    rng = np.random.default_rng(8)
    n = 100_000
    xi, yi = rng.integers(-spread, spread, n, dtype=np.int32), rng.integers(0, 30_000, n, dtype=np.int32)
    xi[:1000] = np.arange(-500, 500) * 50            # on the cells' edges: x a whole multiple of the cell
    for scales, offsets in (((0.01, 0.001), (500_000.0, 5_000_000.0)), ((0.01, 0.001), (-0.25, 0.0)),
                            ((-0.01, 0.001), (500_000.0, 5_000_000.0))):
        x, y = xi * scales[0] + offsets[0], yi * scales[1] + offsets[1]
        for cell in (0.5, 1.7):
            thin = GridThinner(cell)
            assert np.array_equal(thin.select_raw(xi, yi, scales, offsets), thin.select(x, y)), (scales, cell)
    assert np.array_equal(thin.select_raw(xi[:0], yi[:0], scales, offsets), np.arange(0))


@pytest.mark.parametrize("spread", [40_000, 4_000_000])     # boxes on the owner table's cells, and on points
def test_grid_thinner_with_boxes_keeps_the_cells_that_meet_them(spread):
    from plugin.core.io.thin import inside_any

    rng = np.random.default_rng(4)
    n, cell = 100_000, 0.5
    xi, yi = rng.integers(-spread, spread, n, dtype=np.int32), rng.integers(0, 30_000, n, dtype=np.int32)
    scales, offsets = (0.01, 0.001), (500_000.0, 5_000_000.0)
    x, y = xi * scales[0] + offsets[0], yi * scales[1] + offsets[1]
    boxes = np.array([(499_900.3, 5_000_010.1, 500_050.2, 5_000_020.7),
                      (500_100.0, 4_999_000.0, 500_100.2, 5_000_001.0), (400_000.0, 0.0, 400_001.0, 9e6)])
    thin = GridThinner(cell)
    every = thin.select_raw(xi, yi, scales, offsets)
    got = thin.select_raw(xi, yi, scales, offsets, boxes)
    assert np.all(np.diff(got) > 0) and np.isin(got, every).all()
    inside = every[inside_any(x[every], y[every], boxes)]
    assert np.isin(inside, got).all() and inside.size > 50              # every kept point inside a box stays
    extra = np.setdiff1d(got, inside)                                    # the others share a cell with a box
    near = np.zeros(extra.size, bool)
    for x0, y0, x1, y1 in boxes:
        near |= ((x[extra] >= x0 - cell) & (x[extra] <= x1 + cell) & (y[extra] >= y0 - cell) & (y[extra] <= y1 + cell))
    assert near.all()
    if spread > 100_000:                                                 # sorted cells: the points' own test
        assert np.array_equal(got, inside)
    assert thin.select_raw(xi, yi, scales, offsets, boxes[2:]).size == 0


def test_the_reading_helpers_answer_as_their_plain_numpy_forms():
    from plugin.core.io.las import _count_sources, _id_counts
    from plugin.core.io.thin import inside_any

    rng = np.random.default_rng(9)
    x, y = rng.uniform(0, 1000, 50_000), rng.uniform(0, 300, 50_000)
    cases = [[(-5, -5, 2000, 100)], [(200, 100, 400, 250), (350, -10, 1200, 120)], [(2000, 0, 3000, 10)],
             [(-1, -1, 1001, 301)], [(0, 0, 500, 300), (x.min(), y.min(), x.min(), y.max())]]
    for boxes in cases:
        plain = np.zeros(x.size, bool)
        for x0, y0, x1, y1 in boxes:
            plain |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        assert np.array_equal(inside_any(x, y, np.array(boxes, float)), plain), boxes
    for ids in (np.full(1000, 7, np.uint16), rng.integers(0, 40, 1000).astype(np.uint16),
                np.array([65535, 0, 65535], np.uint16)):
        sources = np.zeros(1 << 16, np.int64)
        _count_sources(sources, ids)
        _count_sources(sources, ids[:10])
        assert np.array_equal(sources, np.bincount(ids, minlength=1 << 16) + np.bincount(ids[:10], minlength=1 << 16))
        got, plain = _id_counts(ids), np.unique(ids, return_counts=True)
        assert all(np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(got, plain))
    assert all(np.array_equal(a, b) for a, b in zip(_id_counts(np.array([3, 1, 3])), ([1, 3], [1, 2])))
    from plugin.core.arrays import unique_inverse

    for key, size in ((rng.integers(0, 50, 1000), 50), (rng.integers(0, 10 ** 6, 1000), 10 ** 6), (np.arange(0), 5)):
        got, plain = unique_inverse(key, size), np.unique(key, return_inverse=True)
        assert np.array_equal(got[0], plain[0]) and np.array_equal(got[1], plain[1])


def test_grid_thinning_does_not_bias_a_flat_roof():
    """At 400 points per square metre, a flat roof 1 cm above a cell boundary keeps points whose
    height noise averages zero (cubes would keep the noise's lower tail below the boundary)."""
    rng = np.random.default_rng(5)
    n = 1_000_000
    x, y = rng.uniform(0, 50, n), rng.uniform(0, 50, n)
    z = 10.01 + rng.normal(0, 0.025, n)
    keep = GridThinner(0.5).select(x, y, z)
    assert keep.size == 100 * 100
    assert abs(np.mean(z[keep]) - 10.01) < 3 * 0.025 / np.sqrt(keep.size)


def test_read_strips_thinned_keeps_file_indices(sim_small, tmp_path):
    from plugin.core.io import las as lasio

    full = lasio.read_strips(sim_small.strips[:1])[0]
    thin = lasio.read_strips(sim_small.strips[:1], thin=GridThinner(2.0), chunk_size=10_000)[0]
    assert thin.extra["points_read"] == full.n and 0 < thin.n < full.n
    assert np.all(np.diff(thin.index) > 0)
    for f in ("x", "y", "z", "gps_time", "scan_angle_deg", "point_source"):
        assert np.array_equal(getattr(thin, f), getattr(full, f)[thin.index]), f
    assert thin.intensity is None and thin.classification is None     # not used by the calibration
    at = lasio.read_points_at(sim_small.strips[0], thin.index, chunk_size=7_000)
    assert np.array_equal(at["x"], thin.x) and np.array_equal(at["z"], thin.z)
    split = lasio.read_strips(sim_small.strips[:1], split_by_point_source=True, thin=GridThinner(2.0))
    assert [s.extra["points_read"] for s in split] == [full.n]


# --- the same planes at any density --------------------------------------------------------------
def _scene(density, seed=4):
    """Four tilted terrain facets (50 x 50 m) and six gable roofs (two 12 x 6 m faces each) sampled
    uniformly at ``density`` points per square metre, split alternately into two strips offset by
    decimetres. Returns (xyz per strip, true face per point per strip (-1: none), true planes)."""
    rng = np.random.default_rng(seed)
    planes, boxes = [], []
    for i in range(2):
        for j in range(2):
            s, a = np.radians(rng.uniform(2, 8)), rng.uniform(0, 2 * np.pi)
            n = np.array([np.sin(s) * np.sin(a), np.sin(s) * np.cos(a), np.cos(s)])
            planes.append(np.append(n, -n @ [25 + 50 * i, 25 + 50 * j, 0.0]))
            boxes.append((50 * i, 50 * i + 50, 50 * j, 50 * j + 50))
    for b in range(6):
        cx, cy = 17 + 33 * (b % 3), 25 + 50 * (b // 3)
        pitch = np.radians(rng.uniform(20, 40))
        for side in (-1, 1):
            n = np.array([0.0, -side * np.sin(pitch), np.cos(pitch)])
            planes.append(np.append(n, -n @ [cx, cy + side * 6.0, 9.0]))
            boxes.append((cx - 6, cx + 6) + tuple(sorted((cy, cy + side * 6.0))))
    planes = np.array(planes)
    n = int(density * 100 * 100)
    xy = rng.uniform(0, 100, (n, 2))
    face = np.full(n, -1)
    z = np.full(n, -np.inf)
    for k, (x0, x1, y0, y1) in enumerate(boxes):
        inside = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
        zk = -(planes[k, 0] * xy[:, 0] + planes[k, 1] * xy[:, 1] + planes[k, 3]) / planes[k, 2]
        up = inside & (zk > z)
        z[up], face[up] = zk[up], k
    xyz = np.column_stack([xy, z]) + rng.normal(size=(n, 3)) * [0.015, 0.015, 0.03]
    parts = [np.arange(0, n, 2), np.arange(1, n, 2)]
    return ([xyz[p] + [0.0, 0.0, 0.2 * k] for k, p in enumerate(parts)], [face[p] for p in parts], planes)


def test_plane_search_after_thinning_does_not_depend_on_the_density():
    """The scene at 4 and at 80 points per square metre, each thinned as calibrate reads it: the
    same faces are found, with fits as good (the raw 80 pts/m2 cloud finds hardly any)."""
    from plugin.core.planes.match import extract_planes

    found = {}
    for density in (4, 80):
        xyz, face, truth = _scene(density)
        kept = [GridThinner(0.5).select(*x.T) for x in xyz]
        planes = extract_planes([x[k] for x, k in zip(xyz, kept)],
                                [np.tile([0.015, 0.015, 0.03], (k.size, 1)) for k in kept])
        faces = {}
        for p in planes:
            lab = np.concatenate([face[k][kept[k][m]] for k, m in p.members.items()])
            vals, cnt = np.unique(lab, return_counts=True)
            if vals[np.argmax(cnt)] >= 0 and cnt.max() >= 0.95 * lab.size:
                f = int(vals[np.argmax(cnt)])
                ang = np.degrees(np.arccos(min(1.0, abs(float(p.normal @ truth[f, :3])))))
                faces[f] = (ang, p.sigma0)
        found[density] = faces
    assert len(found[4]) == truth.shape[0]
    assert set(found[80]) == set(found[4])
    for f, (ang, s0) in found[4].items():
        assert found[80][f][0] <= max(2.0 * ang, 0.1) and found[80][f][1] <= 1.2 * s0


def test_the_segmentation_in_slices_labels_as_in_one_pass(monkeypatch):
    """The growth gathers its frontier's candidates in slices and tests in blocks (bounded
    memory): with slices of a few hundred points the labels are those of the default slices."""
    from plugin.core.planes import segment
    from plugin.core.planes.model import PlaneParams
    from plugin.core.progress import ensure

    xyz = _scene(8)[0][0]
    xyz = xyz[GridThinner(0.5).select(*xyz.T)]
    sig = (0.015 + 0.02 * np.random.default_rng(4).random(xyz.shape)).astype(np.float32)
    labels = []
    for slice_, block in ((segment.FRONTIER_SLICE, segment.TEST_BLOCK), (300, 500)):
        monkeypatch.setattr(segment, "FRONTIER_SLICE", slice_)
        monkeypatch.setattr(segment, "TEST_BLOCK", block)
        labels.append(segment._StripSegmenter(xyz, sig, PlaneParams(), ensure(None)).run()[0])
    assert labels[0].max() >= 10 and np.array_equal(labels[0], labels[1])


# --- too few planes ----------------------------------------------------------------------------------
def _roof_regions(sim, path, count):
    """A GeoJSON of ``count`` roof faces' outlines (the truth's polygons) in the strips' CRS."""
    from plugin.core.geo.crs import CrsTransformer

    utm = CrsTransformer("EPSG:32632")
    def area(f):
        q = np.asarray(f["polygon_l"], float)[:, :2]
        return 0.5 * abs(np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]))

    faces = sorted((p for p in sim.truth_data["planes"] if p["kind"] == "roof" and p["slope_deg"] > 10),
                   key=lambda f: -area(f))[:count]
    feats = []
    for f in faces:
        e, n, _ = utm.from_ecef(sim.frame.to_ecef(np.asarray(f["polygon_l"], float)))
        c = np.array([e.mean(), n.mean()])
        ring = (np.column_stack([e, n]) - c) * 0.8 + c          # inside the face's outline
        feats.append({"type": "Feature", "properties": {"name": str(f["id"])},
                      "geometry": {"type": "Polygon", "coordinates": [ring.tolist() + [ring[0].tolist()]]}})
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats,
                                "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32632"}}}))
    return str(path)


def test_calibrate_refuses_or_warns_when_the_planes_are_too_few(sim_small, tmp_path, capsys):
    from plugin import cli

    (tmp_path / "in").mkdir()
    two = _roof_regions(sim_small, tmp_path / "in" / "two.geojson", 2)
    code = cli.main(["calibrate", "--quiet", "--config", sim_small.config, "--planes", "regions", "--regions", two,
                     "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert code != 0 and "calibration refused: only 2 tie planes for 4 free parameters" in err
    assert "Traceback" not in err
    eight = _roof_regions(sim_small, tmp_path / "in" / "eight.geojson", 8)
    out = tmp_path / "b"
    code = cli.main(["calibrate", "--config", sim_small.config, "--planes", "regions", "--regions", eight,
                     "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    cal = json.load(open(out / "calibration.json"))
    assert cal["warnings"][0].startswith("weak geometry: only 8 tie planes for 4 free parameters")
    assert cal["geometry_check"]["sufficiency"]["summary"].startswith("weak: only 8 tie planes")
    assert "warning: weak geometry: only 8 tie planes" in printed
