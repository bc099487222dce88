"""``PreparedCad``: the CAD's search structures built once give the same inspection as building
them per call, survive pickling (rebuilt lazily), and are built only once per object."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import trimesh

from cvrepair_rs import archive, io
from cvrepair_rs.errors import InputError
from cvrepair_rs.identify import IdentifyParams, PreparedCad, identify


@pytest.fixture(scope="module")
def lump(simulated):
    folder = simulated("clay_lump", seed=0)
    scan = archive.read_scan(folder / "clay_lump.h5", load_truth=True)
    poses = {"T_table_laser": scan.truth["T_table_laser"], "T_table_stage": scan.truth["T_table_stage"]}
    return folder / "pipe.stl", scan, poses


def _assert_same(a, b, same_arrays: bool = True) -> None:
    """Same inspection. Floats agree to 1e-9 (not bit for bit: the ICP's parallel reductions
    may sum in another order from one call to the next, about 1e-15 mm)."""
    assert len(a.defects) == len(b.defects) >= 1
    for da, db in zip(a.defects, b.defects, strict=True):
        assert da["kind"] == db["kind"] and da["n_points"] == db["n_points"]
        for key in ("volume_mm3", "max_height_mm", "area_mm2", "near_sharp_edge_fraction"):
            assert da[key] == pytest.approx(db[key], rel=1e-9, abs=1e-12), key
        np.testing.assert_allclose(da["centroid_mm"], db["centroid_mm"], atol=1e-9)
    for ia, ib in zip(a.defect_points, b.defect_points, strict=True):
        np.testing.assert_array_equal(ia, ib)
    np.testing.assert_allclose(a.registration["T_stage_part0"], b.registration["T_stage_part0"], atol=1e-12)
    assert a.registration["iterations"] == b.registration["iterations"]
    np.testing.assert_allclose(a.cloud.scalars["deviation"], b.cloud.scalars["deviation"], atol=1e-9)
    np.testing.assert_array_equal(a.deviation_map.label, b.deviation_map.label)
    assert [s["centroid_mm"][0] for s in a.suppressed] == pytest.approx([s["centroid_mm"][0] for s in b.suppressed])
    assert a.thresholds["seed_threshold_mm"] == pytest.approx(b.thresholds["seed_threshold_mm"], rel=1e-9)
    # the content hash is of the arrays: a trimesh with merged vertices hashes otherwise
    assert (a.source["cad_sha256"] == b.source["cad_sha256"]) is same_arrays


def test_prepared_cad_gives_the_same_inspection_and_is_built_once(lump):
    stl, scan, poses = lump
    plain = identify(scan, None, stl, **poses)
    cad = PreparedCad.from_mesh(stl)
    assert cad.native_builds == 0, "the native mesh is built lazily"
    first = identify(scan, None, cad, **poses)
    second = identify(scan, None, cad, **poses)
    assert cad.native_builds == 1, "a second identify rebuilt the CAD's BVH"
    _assert_same(plain, first)
    _assert_same(first, second)
    # a trimesh loaded with vertex merging (the batch's way) gives the same inspection
    _assert_same(plain, identify(scan, None, trimesh.load(stl, force="mesh"), **poses), same_arrays=False)
    # the prepared CAD's cost lands in the first call only
    assert second.timings["prepare_cad"] < plain.timings["prepare_cad"]
    for phase in ("prepare_cad", "reconstruct", "register", "deviation", "segment"):
        assert plain.timings[phase] > 0, phase
    # and it is the defect the simulator put there
    d = first.defects[0]
    assert np.linalg.norm(np.asarray(d["centroid_mm"]) - scan.truth["defect_centroid_P"][0]) < 0.3


def test_an_archive_path_gives_the_same_inspection_as_its_scan(lump, simulated):
    """The CLI hands identify the archive's path (so the profiles are freed once reconstructed);
    with the archive's nominal scanner pose, that path runs the calibration-dependent step the
    explicit-pose calls above skip."""
    stl, scan, _ = lump
    path = simulated("clay_lump", seed=0) / "clay_lump.h5"
    from_path = identify(path, None, stl, allow_nominal=True)
    _assert_same(identify(scan, None, stl, allow_nominal=True), from_path)
    assert from_path.source["mount"] == scan.mount and from_path.source["archive"] == str(path)
    assert "intensity" not in from_path.cloud.scalars  # not read: the stage does not use it


def test_pickled_prepared_cad_rebuilds_lazily_and_agrees(lump):
    stl, scan, poses = lump
    cad = PreparedCad.from_mesh(stl).prepare()
    assert cad.native_builds == 1
    clone = pickle.loads(pickle.dumps(cad))
    assert clone.sha256 == cad.sha256 and clone.native_builds == 0
    np.testing.assert_array_equal(clone.sharp_edge_segments(30.0), cad.sharp_edge_segments(30.0))
    _assert_same(identify(scan, None, cad, **poses), identify(scan, None, clone, **poses))
    assert clone.native_builds == 1


def test_content_hash_and_sharp_edges_do_not_depend_on_how_the_mesh_was_given(lump):
    stl, _, _ = lump
    verts, faces = io.load_mesh(stl)  # an STL: every triangle with its own three corners
    by_path, by_arrays = PreparedCad.from_mesh(stl), PreparedCad.from_mesh((verts, faces))
    assert by_path.sha256 == by_arrays.sha256
    moved = verts.copy()
    moved[0, 0] += 1e-6
    assert PreparedCad(moved, faces).sha256 != by_path.sha256
    # The pipe's end rims are sharp (90 deg). They used to be found only for a trimesh loaded
    # with vertex merging, never for an STL path: the edges are looked up on merged vertices.
    merged = trimesh.load(stl, force="mesh")
    seg_path = by_path.sharp_edge_segments(30.0)
    seg_tri = PreparedCad.from_mesh(merged).sharp_edge_segments(30.0)
    assert seg_path.shape[0] == seg_tri.shape[0] > 100
    r = np.hypot(seg_path[..., 1], seg_path[..., 2])
    lo, hi = PreparedCad.from_mesh(merged).axis_radius_range_mm
    assert np.all((np.abs(r - lo) < 1e-3) | (np.abs(r - hi) < 1e-3)), "sharp edges off the rims"
    samples = by_path.sharp_edge_samples(30.0, 0.5)
    gaps = np.linalg.norm(np.diff(samples, axis=0), axis=1)
    assert np.median(gaps) <= 0.5 + 1e-9


def test_native_sharp_edges_are_the_trimesh_reference_edges(lump):
    """PreparedCad's edges come from the core; as a set they equal the trimesh reference's on
    the pipe (both rims) and on a mesh with sharp edges at several angles (a hexagonal prism)."""
    from cvrepair_rs.identify import _sharp_edge_segments

    def as_set(seg):
        return {tuple(sorted((tuple(np.round(a, 9)), tuple(np.round(b, 9))))) for a, b in seg}

    stl, _, _ = lump
    cad = PreparedCad.from_mesh(stl)
    for angle in (30.0, 89.0, 91.0):
        native, ref = cad.sharp_edge_segments(angle), _sharp_edge_segments(cad.vertices, cad.faces, angle)
        assert native.shape == ref.shape and as_set(native) == as_set(ref), angle
    prism = trimesh.creation.cylinder(radius=5.0, height=8.0, sections=6)
    hexa = PreparedCad(prism.vertices, prism.faces)
    for angle in (30.0, 59.0, 61.0, 89.0, 91.0):
        native, ref = hexa.sharp_edge_segments(angle), _sharp_edge_segments(hexa.vertices, hexa.faces, angle)
        assert as_set(native) == as_set(ref), angle
    assert hexa.sharp_edge_segments(59.0).shape[0] == 18 and hexa.sharp_edge_segments(61.0).shape[0] == 12


def test_bad_cad_arrays_are_refused_with_the_field_named():
    with pytest.raises(InputError, match="faces must be"):
        PreparedCad(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(InputError, match="vertices must be"):
        PreparedCad(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="cad_mesh"):
        PreparedCad.from_mesh(42)


def test_sharp_edges_of_a_fresh_prepared_cad_do_not_wait_on_its_own_lock(lump):
    """The edges need the native mesh; asked for first (the mesh not built yet), they must build
    it, not wait for ever on the lock the mesh's build takes (a deadlock a test run once hit)."""
    import threading

    stl, _, _ = lump
    cad = PreparedCad.from_mesh(stl)
    done: list = []
    worker = threading.Thread(target=lambda: done.append(cad.sharp_edge_segments(30.0)), daemon=True)
    worker.start()
    worker.join(timeout=60)
    assert done, "sharp_edge_segments() on a fresh PreparedCad did not return within 60 s"
    assert cad.native_builds == 1 and len(done[0]) > 0


def test_background_preparation_builds_once_and_equals_prepare(lump):
    stl, _, _ = lump
    angle = IdentifyParams().sharp_edge_angle_deg
    cad = PreparedCad.from_mesh(stl)
    built = cad.prepare_in_background()
    assert built.result(timeout=120) is cad and cad.native_builds == 1
    reference = PreparedCad.from_mesh(stl).prepare()
    np.testing.assert_array_equal(cad.sharp_edge_segments(angle), reference.sharp_edge_segments(angle))
    assert cad.sharp_edge_segments(angle).shape[0] > 0
    # prepared already: a finished future, nothing built again
    again = cad.prepare_in_background()
    assert again.done() and again.result() is cad and cad.native_builds == 1
