"""Point cloud IO: round trips for every format, every bad input, the non-finite warning."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import (
    UppnetWarning,
    read_kitti_bin,
    read_point_cloud,
    write_kitti_bin,
    write_point_cloud,
)


@pytest.fixture
def cloud() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    points = rng.uniform(-40.0, 40.0, size=(257, 3)).astype(np.float32)
    intensity = rng.uniform(0.0, 1.0, size=257).astype(np.float32)
    return points, intensity


def _write_pcd(path, points, intensity=None, data="binary"):
    """A PCD v0.7 file written by hand (float32 x y z [intensity]), as PCL writes it."""
    columns = [np.asarray(points, np.float32)[:, i] for i in range(3)]
    names = ["x", "y", "z"]
    if intensity is not None:
        columns.append(np.asarray(intensity, np.float32))
        names.append("intensity")
    n = len(columns[0])
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(names)}\n"
              f"SIZE {' '.join(['4'] * len(names))}\nTYPE {' '.join(['F'] * len(names))}\n"
              f"COUNT {' '.join(['1'] * len(names))}\nWIDTH {n}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()
    if data == "ascii":
        body = "".join(" ".join(repr(float(v)) for v in row) + "\n"
                       for row in np.column_stack(columns).tolist()).encode()
    elif data == "binary":
        body = np.column_stack(columns).astype("<f4").tobytes()
    else:
        import lzf

        raw = b"".join(column.astype("<f4").tobytes() for column in columns)
        packed = lzf.compress(raw, 2 * len(raw) + 64)  # random floats do not shrink
        body = np.array([len(packed), len(raw)], "<u4").tobytes() + packed
    path.write_bytes(header + body)


def _write_ascii_ply(path, points):
    """An ASCII PLY written with plyfile (float32 x y z)."""
    from plyfile import PlyData, PlyElement

    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    for i, name in enumerate("xyz"):
        vertex[name] = points[:, i]
    PlyData([PlyElement.describe(vertex, "vertex")], text=True).write(str(path))


def _assert_error(path, *fragments, reader=read_point_cloud):
    with pytest.raises(UppnetError) as info:
        reader(path)
    message = str(info.value)
    assert "\n" not in message
    assert path.name in message
    for fragment in fragments:
        assert fragment in message, message
    return message


# ---- round trips ---------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".ply", ".npy"])
def test_write_read_round_trip_with_intensity(tmp_path, cloud, suffix):
    points, intensity = cloud
    path = write_point_cloud(tmp_path / f"cloud{suffix}", points, intensity)
    read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    assert read_points.dtype == np.float32 and read_points.shape == (257, 3)
    np.testing.assert_array_equal(read_points, points)
    assert read_intensity.dtype == np.float32
    np.testing.assert_array_equal(read_intensity, intensity)


@pytest.mark.parametrize("suffix", [".ply", ".npy"])
def test_write_read_round_trip_without_intensity(tmp_path, cloud, suffix):
    points, _ = cloud
    path = write_point_cloud(tmp_path / f"cloud{suffix}", points.astype(np.float64))
    read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    np.testing.assert_array_equal(read_points, points)
    assert read_intensity is None
    np.testing.assert_array_equal(read_point_cloud(path), points)


def test_ply_is_binary(tmp_path, cloud):
    path = write_point_cloud(tmp_path / "cloud.ply", *cloud)
    header = path.read_bytes()[:200]
    assert b"format binary_little_endian" in header
    assert b"property float intensity" in header


def test_kitti_bin_round_trip(tmp_path, cloud):
    points, intensity = cloud
    records = np.column_stack([points, intensity])
    path = write_kitti_bin(tmp_path / "000000.bin", records)
    assert path.stat().st_size == 257 * 16
    np.testing.assert_array_equal(read_kitti_bin(path), records)
    read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    np.testing.assert_array_equal(read_points, points)
    np.testing.assert_array_equal(read_intensity, intensity)


@pytest.mark.parametrize("with_intensity", [False, True])
@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_read(tmp_path, cloud, with_intensity, data):
    points, intensity = cloud
    path = tmp_path / "cloud.pcd"
    _write_pcd(path, points, intensity if with_intensity else None, data)
    read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    np.testing.assert_array_equal(read_points, points)  # repr() of a float32 round-trips exactly
    if with_intensity:
        np.testing.assert_array_equal(read_intensity, intensity)
    else:
        assert read_intensity is None


def test_ascii_ply_read(tmp_path, cloud):
    points, _ = cloud
    path = tmp_path / "cloud.ply"
    _write_ascii_ply(path, points)
    np.testing.assert_array_equal(read_point_cloud(path), points)


def test_xyz_read(tmp_path):
    points = np.array([[1.5, -2.0, 3.25], [0.0, 0.5, -7.75], [10.0, 20.0, 30.0]], dtype=np.float32)
    path = tmp_path / "cloud.xyz"
    path.write_text("".join(f"{x} {y} {z}\n" for x, y, z in points))
    read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    np.testing.assert_array_equal(read_points, points)
    assert read_intensity is None


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_npy_any_float_dtype(tmp_path, dtype):
    array = np.array([[1.0, 2.0, 3.0, 0.25], [4.0, 5.0, 6.0, 0.5]], dtype=dtype)
    path = tmp_path / "cloud.npy"
    np.save(path, array)
    points, intensity = read_point_cloud(path, return_intensity=True)
    assert points.dtype == np.float32 and intensity.dtype == np.float32
    np.testing.assert_array_equal(points, array[:, :3].astype(np.float32))
    np.testing.assert_array_equal(intensity, np.array([0.25, 0.5], dtype=np.float32))


def test_uppercase_extension(tmp_path, cloud):
    points, _ = cloud
    path = tmp_path / "CLOUD.NPY"
    with open(path, "wb") as handle:
        np.save(handle, points)
    np.testing.assert_array_equal(read_point_cloud(path), points)


# ---- overwrite -----------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".ply", ".npy", ".bin"])
def test_overwrite_false_refuses_and_keeps_file(tmp_path, cloud, suffix):
    points, intensity = cloud
    path = tmp_path / f"cloud{suffix}"
    if suffix == ".bin":
        write_kitti_bin(path, np.column_stack([points, intensity]))
    else:
        write_point_cloud(path, points, intensity)
    before = path.read_bytes()
    with pytest.raises(UppnetError) as info:
        if suffix == ".bin":
            write_kitti_bin(path, np.zeros((3, 4)), overwrite=False)
        else:
            write_point_cloud(path, points[:5] + 1.0, overwrite=False)
    assert path.name in str(info.value) and "exists" in str(info.value)
    assert path.read_bytes() == before
    # overwrite=True (the default) replaces it
    if suffix != ".bin":
        write_point_cloud(path, points[:5])
        assert read_point_cloud(path).shape == (5, 3)


def test_write_rejects_bad_input(tmp_path, cloud):
    points, intensity = cloud
    with pytest.raises(UppnetError, match=r"cloud\.pcd.*cannot write"):
        write_point_cloud(tmp_path / "cloud.pcd", points)
    with pytest.raises(UppnetError, match=r"\(N, 3\)"):
        write_point_cloud(tmp_path / "cloud.npy", points[:, :2])
    with pytest.raises(UppnetError, match="intensity"):
        write_point_cloud(tmp_path / "cloud.npy", points, intensity[:10])
    with pytest.raises(UppnetError, match="empty"):
        write_point_cloud(tmp_path / "cloud.ply", np.zeros((0, 3)))
    with pytest.raises(UppnetError, match=r"\(N, 4\)"):
        write_kitti_bin(tmp_path / "scan.bin", points)
    assert list(tmp_path.iterdir()) == []


# ---- bad input -----------------------------------------------------------------------------
def test_missing_file(tmp_path):
    for suffix in (".ply", ".pcd", ".xyz", ".bin", ".npy"):
        _assert_error(tmp_path / f"absent{suffix}", "not found")
    _assert_error(tmp_path / "absent.bin", "not found", reader=read_kitti_bin)


def test_unknown_extension(tmp_path):
    path = tmp_path / "cloud.e57"
    path.write_bytes(b"\x00" * 64)
    _assert_error(path, "unknown point cloud extension .e57")
    bare = tmp_path / "cloud"
    bare.write_bytes(b"\x00" * 64)
    _assert_error(bare, "unknown point cloud extension")


def test_bin_size_not_multiple_of_16(tmp_path):
    path = tmp_path / "000001.bin"
    path.write_bytes(np.zeros(9, dtype=np.float32).tobytes())  # 36 bytes
    _assert_error(path, "36 bytes", "multiple of 16")
    _assert_error(path, "multiple of 16", reader=read_kitti_bin)


def test_empty_clouds(tmp_path):
    empty_bin = tmp_path / "empty.bin"
    empty_bin.write_bytes(b"")
    _assert_error(empty_bin, "empty")
    empty_npy = tmp_path / "empty.npy"
    np.save(empty_npy, np.zeros((0, 3), dtype=np.float32))
    _assert_error(empty_npy, "empty")
    empty_ply = tmp_path / "empty.ply"
    empty_ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    )
    _assert_error(empty_ply, "empty")
    zero_bytes = tmp_path / "zero.pcd"
    zero_bytes.write_bytes(b"")
    _assert_error(zero_bytes, "empty")


def test_bad_npy_shape_and_contents(tmp_path):
    for name, array in (
        ("one_d.npy", np.zeros(12, dtype=np.float32)),
        ("five_cols.npy", np.zeros((4, 5), dtype=np.float32)),
        ("three_d.npy", np.zeros((2, 3, 3), dtype=np.float32)),
    ):
        path = tmp_path / name
        np.save(path, array)
        _assert_error(path, "shape", str(tuple(array.shape)))
    text = tmp_path / "strings.npy"
    np.save(text, np.array([["a", "b", "c"]]))
    _assert_error(text, "dtype")
    garbage = tmp_path / "garbage.npy"
    garbage.write_bytes(b"this is not an npy file at all")
    _assert_error(garbage, "not a readable .npy")


def test_corrupt_files(tmp_path, cloud):
    points, intensity = cloud
    garbage_ply = tmp_path / "garbage.ply"
    garbage_ply.write_bytes(b"\x00\x01\x02 not a ply header\n" * 8)
    _assert_error(garbage_ply, "not a PLY file")
    garbage_pcd = tmp_path / "garbage.pcd"
    garbage_pcd.write_text("hello\nworld\n")
    _assert_error(garbage_pcd, "not a valid .pcd")
    garbage_xyz = tmp_path / "garbage.xyz"
    garbage_xyz.write_text("one two three\nfour five six\n")
    _assert_error(garbage_xyz, "could not read .xyz")
    # truncated files: the header is checked against the file's length
    whole = tmp_path / "whole.ply"
    write_point_cloud(whole, points, intensity)
    data = whole.read_bytes()
    cut_binary = tmp_path / "cut_binary.ply"
    cut_binary.write_bytes(data[: len(data) - 100])
    _assert_error(cut_binary, "truncated PLY", "257 vertices")
    ascii_ply = tmp_path / "ascii.ply"
    _write_ascii_ply(ascii_ply, points)
    lines = ascii_ply.read_text().splitlines(keepends=True)
    cut_ascii = tmp_path / "cut_ascii.ply"
    cut_ascii.write_text("".join(lines[:-50]))
    _assert_error(cut_ascii, "truncated PLY", "257 vertices")
    for data_format in ("ascii", "binary", "binary_compressed"):
        pcd = tmp_path / "whole.pcd"
        _write_pcd(pcd, points, intensity, data_format)
        data = pcd.read_bytes()
        cut_pcd = tmp_path / f"cut_{data_format}.pcd"
        cut_pcd.write_bytes(data[: 2 * len(data) // 3])
        _assert_error(cut_pcd, "truncated PCD", "257 points")


def test_directory_is_not_a_file(tmp_path):
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    _assert_error(folder, "not a regular file")


# ---- non-finite rows -----------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".npy", ".bin", ".xyz"])
def test_some_non_finite_rows_dropped_with_warning(tmp_path, cloud, suffix):
    points, intensity = cloud
    records = np.column_stack([points, intensity])
    bad_rows = [3, 50, 51, 200]
    records[3, 0] = np.nan
    records[50, 2] = np.inf
    records[51, 1] = -np.inf
    records[200, 3 if suffix != ".xyz" else 1] = np.nan
    path = tmp_path / f"noisy{suffix}"
    if suffix == ".npy":
        np.save(path, records)
    elif suffix == ".bin":
        records.astype("<f4").tofile(path)
    else:
        path.write_text("".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in records[:, :3].tolist()))
    keep = np.setdiff1d(np.arange(257), bad_rows)
    with pytest.warns(UppnetWarning) as caught:
        read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    messages = [str(w.message) for w in caught if issubclass(w.category, UppnetWarning)]
    assert len(messages) == 1
    assert path.name in messages[0] and "dropped 4 of 257" in messages[0]
    assert read_points.shape == (253, 3)
    np.testing.assert_array_equal(read_points, records[keep, :3].astype(np.float32))
    if suffix != ".xyz":
        np.testing.assert_array_equal(read_intensity, records[keep, 3].astype(np.float32))
    if suffix == ".bin":
        with pytest.warns(UppnetWarning, match="dropped 4 of 257"):
            assert read_kitti_bin(path).shape == (253, 4)


def test_clean_cloud_gives_no_warning(tmp_path, cloud):
    path = write_point_cloud(tmp_path / "clean.npy", *cloud)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_point_cloud(path)


def test_all_rows_non_finite(tmp_path):
    path = tmp_path / "nan.npy"
    np.save(path, np.full((6, 3), np.nan))
    _assert_error(path, "all 6 points have non-finite values")
    scan = tmp_path / "nan.bin"
    np.full((5, 4), np.inf, dtype="<f4").tofile(scan)
    _assert_error(scan, "all 5 points have non-finite values")
    _assert_error(scan, "non-finite", reader=read_kitti_bin)


# ---- the real KITTI excerpt ----------------------------------------------------------------
def test_read_real_kitti_frame(kitti_excerpt):
    path = kitti_excerpt / "sequences" / "00" / "velodyne" / "000000.bin"
    expected_rows = path.stat().st_size // 16
    points, intensity = read_point_cloud(path, return_intensity=True)
    assert points.shape == (expected_rows, 3) and 120_000 < expected_rows < 130_000
    assert points.dtype == np.float32 and intensity.dtype == np.float32
    assert np.isfinite(points).all()
    assert intensity.shape == (expected_rows,)
    assert intensity.min() >= 0.0 and intensity.max() <= 1.0
    ranges = np.linalg.norm(points[:, :2], axis=1)
    assert ranges.max() < 130.0 and np.median(ranges) > 3.0
    np.testing.assert_array_equal(read_kitti_bin(path)[:, :3], points)


# ---- known values, float64 and LAS/LAZ ------------------------------------------------------
SURVEY_POINTS = np.array([[512345.123, 5402311.456, 101.25],
                          [512346.001, 5402312.999, 99.5],
                          [512399.875, 5402300.125, 120.0]])  # UTM-like: float32 steps of 0.5 m


def test_ply_known_values_by_hand_big_endian_double(tmp_path):
    header = ("ply\nformat binary_big_endian 1.0\ncomment written by hand\nelement vertex 3\n"
              "property double x\nproperty double y\nproperty double z\nproperty uchar intensity\n"
              "element face 0\nproperty list uchar int vertex_indices\nend_header\n").encode()
    body = b"".join(np.array(row, ">f8").tobytes() + bytes([value])
                    for row, value in zip(SURVEY_POINTS, (7, 8, 250)))
    path = tmp_path / "survey.ply"
    path.write_bytes(header + body)
    points, intensity = read_point_cloud(path, return_intensity=True, dtype=np.float64)
    assert points.dtype == np.float64
    np.testing.assert_array_equal(points, SURVEY_POINTS)
    np.testing.assert_array_equal(intensity, [7.0, 8.0, 250.0])
    assert read_point_cloud(path).dtype == np.float32  # the default stays float32


def test_ply_float64_write_round_trip(tmp_path):
    path = write_point_cloud(tmp_path / "survey.ply", SURVEY_POINTS, dtype=np.float64)
    assert b"property double x" in path.read_bytes()[:300]
    np.testing.assert_array_equal(read_point_cloud(path, dtype=np.float64), SURVEY_POINTS)


def test_pcd_known_values_mixed_types_ascii_and_binary(tmp_path):
    fields = ("FIELDS x y z intensity normal\nSIZE 8 8 8 2 4\nTYPE F F F U F\nCOUNT 1 1 1 1 3\n"
              "WIDTH 3\nHEIGHT 1\nPOINTS 3\n")
    ascii_path = tmp_path / "ascii.pcd"
    ascii_path.write_text("VERSION .7\n" + fields + "DATA ascii\n" + "".join(
        f"{x!r} {y!r} {z!r} {i} 0 0 1\n" for (x, y, z), i in zip(SURVEY_POINTS.tolist(), (1, 2, 3))))
    record = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<u2"),
                       ("normal", "<f4", (3,))])
    array = np.zeros(3, record)
    for i, name in enumerate("xyz"):
        array[name] = SURVEY_POINTS[:, i]
    array["intensity"] = (1, 2, 3)
    binary_path = tmp_path / "binary.pcd"
    binary_path.write_bytes(("VERSION .7\n" + fields + "DATA binary\n").encode() + array.tobytes())
    for path in (ascii_path, binary_path):
        points, intensity = read_point_cloud(path, return_intensity=True, dtype=np.float64)
        np.testing.assert_array_equal(points, SURVEY_POINTS)
        np.testing.assert_array_equal(intensity, [1.0, 2.0, 3.0])


def test_pcd_without_xyz_or_with_unknown_data(tmp_path):
    path = tmp_path / "noxyz.pcd"
    path.write_text("FIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
                    "POINTS 1\nDATA ascii\n1 2 3\n")
    _assert_error(path, "no x, y, z coordinate")
    odd = tmp_path / "odd.pcd"
    odd.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
                   "POINTS 1\nDATA zipped\n")
    _assert_error(odd, "unknown DATA 'zipped'")


def _write_las(path, points, intensity):
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(points.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = intensity
    las.write(str(path))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_known_values_keep_survey_precision(tmp_path, suffix):
    path = tmp_path / f"survey{suffix}"
    _write_las(path, SURVEY_POINTS, np.array([100, 200, 65535], np.uint16))
    points, intensity = read_point_cloud(path, return_intensity=True, dtype=np.float64)
    assert points.dtype == np.float64 and intensity.dtype == np.float32
    np.testing.assert_allclose(points, SURVEY_POINTS, rtol=0, atol=1e-9)  # mm scale, exact
    np.testing.assert_array_equal(intensity, [100.0, 200.0, 65535.0])
    as32 = read_point_cloud(path)
    assert as32.dtype == np.float32
    np.testing.assert_array_equal(as32, SURVEY_POINTS.astype(np.float32))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_truncated_or_garbage_las(tmp_path, cloud, suffix):
    points, _ = cloud
    whole = tmp_path / f"whole{suffix}"
    _write_las(whole, points.astype(np.float64) + 1000.0, np.arange(257, dtype=np.uint16))
    data = whole.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) - 200])
    _assert_error(cut, "truncated")
    garbage = tmp_path / f"garbage{suffix}"
    garbage.write_bytes(b"not a las file at all" * 20)
    _assert_error(garbage, f"could not read {suffix[1:].upper()} file")


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_mesh_ply_vertices_after_a_fixed_element_before_the_faces(tmp_path, order):
    """The direct binary read skips fixed-size elements before ``vertex`` and ignores the faces
    after it; the same values as plyfile's parse of every element."""
    from uppnet_runtime.io_ply import _plyfile_vertices

    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(7, 3)).astype(np.float32)
    colours = rng.integers(0, 255, size=(7, 3)).astype(np.uint8)
    endian = "binary_little_endian" if order == "<" else "binary_big_endian"
    header = (f"ply\nformat {endian} 1.0\nelement camera 2\nproperty double k\n"
              "element vertex 7\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
    vertex = np.zeros(7, dtype=[("x", order + "f4"), ("y", order + "f4"), ("z", order + "f4"),
                                ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = xyz.T
    vertex["red"], vertex["green"], vertex["blue"] = colours.T
    faces = b"".join(np.uint8(3).tobytes() + np.array(f, dtype=order + "i4").tobytes()
                     for f in ([0, 1, 2], [3, 4, 5]))
    path = tmp_path / "mesh.ply"
    path.write_bytes(header.encode() + np.array([1.5, -2.0], dtype=order + "f8").tobytes()
                     + vertex.tobytes() + faces)
    points = read_point_cloud(path)
    np.testing.assert_array_equal(points, xyz)
    parsed = _plyfile_vertices(path, 7)
    np.testing.assert_array_equal(np.stack([parsed["x"], parsed["y"], parsed["z"]], axis=1), xyz)
    path.write_bytes(header.encode() + np.array([1.5, -2.0], dtype=order + "f8").tobytes()
                     + vertex.tobytes()[:-5])
    with pytest.raises(UppnetError, match="truncated"):
        read_point_cloud(path)
