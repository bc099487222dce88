"""identify's output files from the fast writers hold what the previous writers wrote.

The previous writers are kept here, verbatim, as the references: the PLY writer that built one
full-size record array, the deviation colours computed over the whole cloud at once, and the
figures drawn through pyplot and saved with PNG's default compression. The fast paths (PLY rows
interleaved block by block, colours block by block, figures drawn on a bare Agg figure and saved
with zlib level 1, files written in a worker thread while the figures are drawn) must give the
same bytes (PLY) and the same pixels (PNG)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import trimesh
from PIL import Image

from cvrepair_rs import identify as ident
from cvrepair_rs import io
from cvrepair_rs.grid import CylGrid
from cvrepair_rs.identify import DeviationMap, Inspection
from cvrepair_rs.reconstruct import Cloud

_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}


def _write_ply_reference(path, points, *, normals=None, scalars=None, comment=""):
    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    fields = [("x", "f8", pts[:, 0]), ("y", "f8", pts[:, 1]), ("z", "f8", pts[:, 2])]
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float32)
        fields += [("nx", "f4", nrm[:, 0]), ("ny", "f4", nrm[:, 1]), ("nz", "f4", nrm[:, 2])]
    for name, values in (scalars or {}).items():
        arr = np.asarray(values)
        code = arr.dtype.str[1:] if arr.dtype.kind in "iu" and arr.dtype.itemsize <= 4 else "f4"
        fields.append((name, code, arr))
    dtype = np.dtype([(name, "<" + code) for name, code, _ in fields])
    rec = np.empty(n, dtype=dtype)
    for name, _, values in fields:
        rec[name] = values
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header += [f"comment {line}" for line in comment.splitlines()]
    header.append(f"element vertex {n}")
    header += [f"property {_PLY_NAMES[code]} {name}" for name, code, _ in fields]
    header.append("end_header")
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(rec.tobytes())


def _deviation_colours_reference(deviation, limit):
    import matplotlib

    cmap = matplotlib.colormaps["RdBu_r"]
    u = np.clip((np.asarray(deviation) + limit) / (2 * limit), 0, 1)
    lut = (cmap(np.arange(cmap.N))[:, :3] * 255 + 0.5).astype(np.uint8)
    return lut[np.minimum((u * cmap.N).astype(np.intp), cmap.N - 1)]


def _cloud_columns(n, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0.0, 40.0, (n, 3)) + np.array([110.0, 0.0, 0.0])
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    scalars = {"deviation": rng.normal(0.0, 0.05, n), "profile": rng.integers(0, 2880, n).astype(np.int32),
               "index": rng.integers(0, 1280, n).astype(np.int64), "red": rng.integers(0, 256, n).astype(np.uint8),
               "flag": rng.random(n) > 0.5}
    return pts, normals, scalars


# a point count that is not a multiple of the writer's block, so the last block is partial
N_POINTS = 2 * io.PLY_BLOCK_ROWS + 12_345


def test_block_ply_writer_writes_the_reference_bytes(tmp_path):
    pts, normals, scalars = _cloud_columns(N_POINTS)
    io.write_ply(tmp_path / "fast.ply", pts, normals=normals, scalars=scalars, comment="frame part\nunits mm")
    _write_ply_reference(tmp_path / "ref.ply", pts, normals=normals, scalars=scalars, comment="frame part\nunits mm")
    assert (tmp_path / "fast.ply").read_bytes() == (tmp_path / "ref.ply").read_bytes()
    # float32 points and no extras take the same path
    io.write_ply(tmp_path / "f32.ply", pts.astype(np.float32))
    _write_ply_reference(tmp_path / "f32ref.ply", pts.astype(np.float32))
    assert (tmp_path / "f32.ply").read_bytes() == (tmp_path / "f32ref.ply").read_bytes()
    io.write_ply(tmp_path / "empty.ply", np.empty((0, 3)), scalars={"deviation": np.empty(0)})
    _write_ply_reference(tmp_path / "emptyref.ply", np.empty((0, 3)), scalars={"deviation": np.empty(0)})
    assert (tmp_path / "empty.ply").read_bytes() == (tmp_path / "emptyref.ply").read_bytes()


def test_block_ply_parsed_back_by_trimesh_holds_the_cloud(tmp_path):
    pts, normals, scalars = _cloud_columns(N_POINTS, seed=1)
    io.write_ply(tmp_path / "c.ply", pts, normals=normals, scalars=scalars)
    raw = trimesh.load(tmp_path / "c.ply").metadata["_ply_raw"]["vertex"]["data"]
    assert raw.shape == (N_POINTS,)
    for k, axis in enumerate("xyz"):
        np.testing.assert_allclose(raw[axis], pts[:, k], rtol=0, atol=1e-9)
    for k, axis in enumerate(("nx", "ny", "nz")):
        np.testing.assert_allclose(raw[axis], normals[:, k], rtol=0, atol=1e-6)
    np.testing.assert_allclose(raw["deviation"], scalars["deviation"], rtol=1e-6, atol=1e-9)
    assert raw["profile"].dtype == np.int32 and np.array_equal(raw["profile"], scalars["profile"])
    assert np.array_equal(raw["red"], scalars["red"])
    np.testing.assert_allclose(raw["index"], scalars["index"], rtol=0, atol=0)  # int64 is stored as float, exactly
    assert np.array_equal(raw["flag"], scalars["flag"].astype(np.float32))


def test_block_ply_writer_needs_a_few_megabytes_whatever_the_size():
    pts, _, scalars = _cloud_columns(400_000, seed=2)
    rgb = np.zeros((pts.shape[0], 3), np.uint8)
    path = __import__("tempfile").mktemp(suffix=".ply")
    tracemalloc.start()
    try:
        io.write_ply(path, pts, scalars={"deviation": scalars["deviation"], "red": rgb[:, 0], "green": rgb[:, 1],
                                         "blue": rgb[:, 2]})
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        __import__("os").unlink(path)
    # the file's vertex data is 400 000 x 31 B = 12.4 MB; one block is 2 MB
    assert peak < 4e6, peak


def test_block_colours_equal_the_whole_cloud_lookup():
    rng = np.random.default_rng(3)
    dev = np.concatenate([rng.normal(0.0, 0.5, N_POINTS), [-10.0, 10.0, -0.7, 0.7, 0.0]])
    for limit in (0.7, 2.5):
        fast = ident.deviation_colours(dev, limit)
        assert fast.dtype == np.uint8 and fast.shape == (dev.shape[0], 3)
        assert np.array_equal(fast, _deviation_colours_reference(dev, limit))


def _synthetic_inspection(n_phi=360, n_x=400, seed=4) -> Inspection:
    """A 25 mm pipe, 200 mm long, with one 1.5 mm excess bump at x = 80 mm, phi = 60 deg."""
    rng = np.random.default_rng(seed)
    r0, height, sigma_mm = 25.0, 1.5, 4.0
    th_c, x_c = np.radians(60.0), 80.0
    cells = CylGrid.of_cells(n_phi, 0.0, 200.0 / n_x, n_x)
    TH, X = np.meshgrid(cells.phi, cells.x, indexing="ij")
    arc = r0 * ((TH - th_c + np.pi) % (2 * np.pi) - np.pi)
    bump = height * np.exp(-0.5 * ((X - x_c) ** 2 + arc**2) / sigma_mm**2)
    smoothed = bump + rng.normal(0.0, 0.004, bump.shape)
    label = (bump > 0.05).astype(np.int32)
    grid = DeviationMap(cells, count=np.full(bump.shape, 4, np.int32), deviation_mm=smoothed.copy(),
                        smoothed_mm=smoothed, radius_mm=np.full(bump.shape, r0), label=label, covered=np.ones(bump.shape, bool))
    n = 60_000
    pth, px = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 200.0, n)
    parc = r0 * ((pth - th_c + np.pi) % (2 * np.pi) - np.pi)
    dev = height * np.exp(-0.5 * ((px - x_c) ** 2 + parc**2) / sigma_mm**2) + rng.normal(0.0, 0.004, n)
    r = r0 + dev
    pts = np.column_stack([px, r * np.cos(pth), r * np.sin(pth)])
    cloud = Cloud(points=pts, frame="part", profile=np.zeros(n, np.int32), index=np.arange(n, dtype=np.int32),
                  station=np.zeros(n, np.int32), theta=pth, scalars={"deviation": dev})
    members = np.flatnonzero(dev > 0.05)
    peak = [x_c, (r0 + height) * np.cos(th_c), (r0 + height) * np.sin(th_c)]
    defect = {"id": 1, "kind": "excess", "volume_mm3": 150.0, "max_height_mm": height, "area_mm2": 300.0,
              "centroid_mm": peak, "peak_mm": peak, "bbox_min_mm": pts[members].min(axis=0).tolist(),
              "bbox_max_mm": pts[members].max(axis=0).tolist(), "point_cloud": "defect_01.ply"}
    thresholds = {"map_sigma_mm": 0.004, "noise_sigma_mm": 0.004, "seed_threshold_mm": 0.02, "min_area_mm2": 2.0}
    return Inspection(defects=[defect], cloud=cloud, registration={}, thresholds=thresholds, deviation_map=grid,
                      defect_points=[members])


def _pyplot_reference(monkeypatch):
    """Route the figures through pyplot and PNG's default compression, as before."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures = []

    def figure(**kwargs):
        fig = plt.figure(**kwargs)
        figures.append(fig)
        return fig

    def save(fig, path):
        fig.savefig(path, format="png")
        plt.close(fig)

    monkeypatch.setattr(ident, "agg_figure", figure)
    monkeypatch.setattr(ident, "save_png", save)
    return figures


@pytest.mark.parametrize("plot, shape", [("plot_deviation_map", (605, 1100, 4)), ("plot_deviation_3d", (660, 990, 4))])
def test_figures_have_the_pixels_of_the_pyplot_path(plot, shape, tmp_path, monkeypatch):
    insp = _synthetic_inspection()
    getattr(ident, plot)(insp, tmp_path / "fast.png")
    fast = np.asarray(Image.open(tmp_path / "fast.png"))
    with monkeypatch.context() as m:
        _pyplot_reference(m)
        getattr(ident, plot)(insp, tmp_path / "ref.png")
    ref = np.asarray(Image.open(tmp_path / "ref.png"))
    assert fast.shape == shape and ref.shape == shape
    assert np.array_equal(fast, ref)
    # the figure shows the bump: strongly red pixels (RdBu_r / coolwarm near +limit) are there,
    # and about as many as the bump's share of the drawn surface suggests (not the whole map)
    red = (fast[..., 0] > 150) & (fast[..., 1] < 90) & (fast[..., 2] < 90)
    assert 1e-4 < red.mean() < 0.05, red.mean()


def test_write_holds_the_reference_files(tmp_path):
    insp = _synthetic_inspection()
    written = insp.write(tmp_path / "out")
    assert set(written) == {"deviation.ply", "defect_01.ply", "deviation_grid.npz", "deviation_map.png",
                            "deviation_3d.png", "defects.json"}
    dev = insp.cloud.scalars["deviation"]
    rgb = _deviation_colours_reference(dev, insp.colour_limit_mm())
    _write_ply_reference(tmp_path / "ref.ply", insp.cloud.points, scalars={
        "deviation": dev, "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]},
        comment="frame part\nunits mm\ndeviation = signed distance to the CAD surface, + outside")
    assert (tmp_path / "out" / "deviation.ply").read_bytes() == (tmp_path / "ref.ply").read_bytes()
    idx = insp.defect_points[0]
    _write_ply_reference(tmp_path / "ref_defect.ply", insp.cloud.points[idx], scalars={"deviation": dev[idx]},
                         comment="frame part\nunits mm\ndefect 1 (excess)")
    assert (tmp_path / "out" / "defect_01.ply").read_bytes() == (tmp_path / "ref_defect.ply").read_bytes()
    with np.load(tmp_path / "out" / "deviation_grid.npz") as z:
        assert np.array_equal(z["smoothed_mm"], insp.deviation_map.smoothed_mm) and np.array_equal(z["label"], insp.deviation_map.label)
    assert not list((tmp_path / "out").glob(".*"))  # no temporary file left behind


def test_write_leaves_no_file_when_a_figure_fails(tmp_path, monkeypatch):
    insp = _synthetic_inspection()

    def broken(insp, path):
        raise RuntimeError("figure failed")

    monkeypatch.setattr(ident, "plot_deviation_3d", broken)
    with pytest.raises(RuntimeError, match="figure failed"):
        insp.write(tmp_path / "out")
    assert not (tmp_path / "out" / "defects.json").exists()
    assert not list((tmp_path / "out").glob(".*.tmp*"))
