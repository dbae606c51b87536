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


def _write_with_open3d(path, points, intensity=None, write_ascii=False):
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(points))
    if intensity is not None:
        pcd.point["intensity"] = o3d.core.Tensor(intensity.reshape(-1, 1))
    assert o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=write_ascii)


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
@pytest.mark.parametrize("write_ascii", [False, True])
def test_pcd_read(tmp_path, cloud, with_intensity, write_ascii):
    points, intensity = cloud
    path = tmp_path / "cloud.pcd"
    _write_with_open3d(path, points, intensity if with_intensity else None, write_ascii)
    read_points, read_intensity = read_point_cloud(path, return_intensity=True)
    np.testing.assert_allclose(read_points, points, rtol=0, atol=1e-5)
    if with_intensity:
        np.testing.assert_allclose(read_intensity, intensity, rtol=0, atol=1e-6)
    else:
        assert read_intensity is None


def test_ascii_ply_read(tmp_path, cloud):
    points, _ = cloud
    path = tmp_path / "cloud.ply"
    _write_with_open3d(path, points, write_ascii=True)  # open3d prints 4 decimals in ASCII PLY
    np.testing.assert_allclose(read_point_cloud(path), points, rtol=0, atol=1e-4)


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
    path = tmp_path / "cloud.las"
    path.write_bytes(b"\x00" * 64)
    _assert_error(path, "unknown point cloud extension .las")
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


def test_corrupt_open3d_files(tmp_path, cloud, capfd):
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
    # truncated files: open3d would hand back uninitialised values for the missing vertices
    whole = tmp_path / "whole.ply"
    write_point_cloud(whole, points, intensity)
    data = whole.read_bytes()
    cut_binary = tmp_path / "cut_binary.ply"
    cut_binary.write_bytes(data[: len(data) - 100])
    _assert_error(cut_binary, "truncated PLY", "257 vertices")
    ascii_ply = tmp_path / "ascii.ply"
    _write_with_open3d(ascii_ply, points, write_ascii=True)
    lines = ascii_ply.read_text().splitlines(keepends=True)
    cut_ascii = tmp_path / "cut_ascii.ply"
    cut_ascii.write_text("".join(lines[:-50]))
    _assert_error(cut_ascii, "truncated PLY", "257 vertices")
    for write_ascii in (False, True):
        pcd = tmp_path / "whole.pcd"
        _write_with_open3d(pcd, points, intensity, write_ascii=write_ascii)
        data = pcd.read_bytes()
        cut_pcd = tmp_path / f"cut_{'ascii' if write_ascii else 'binary'}.pcd"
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
