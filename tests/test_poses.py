"""Tests for fastunc.poses: poses.txt round trips in both formats and malformed input."""

import numpy as np
import pytest

from fastunc.geometry import quat_to_rotmat
from fastunc.poses import nearest_poses, read_matrix, read_pose_matrix, read_poses, transfer_poses, write_poses


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    q = rng.normal(size=(n, 4))
    T[:, :3, :3] = quat_to_rotmat(q)
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 3
    return T


@pytest.mark.parametrize("fmt", ["matrix", "tum"])
def test_round_trip_with_names(tmp_path, fmt):
    T = random_poses(7)
    names = [f"frame-{i:06d}" for i in range(7)]
    path = write_poses(tmp_path / "sub" / "poses.txt", T, names, fmt=fmt)
    got_names, got = read_poses(path)
    assert got_names == names
    np.testing.assert_allclose(got, T, atol=1e-14 if fmt == "matrix" else 1e-12)
    assert not list((tmp_path / "sub").glob("*.tmp"))  # atomic write leaves no temporaries


def test_round_trip_unnamed_matrix_and_tum_defaults(tmp_path):
    T = random_poses(3)
    write_poses(tmp_path / "a.txt", T)
    names, got = read_poses(tmp_path / "a.txt")
    assert names == ["pose-000000", "pose-000001", "pose-000002"]
    np.testing.assert_allclose(got, T, atol=1e-14)  # SVD re-orthonormalisation: last bits only
    write_poses(tmp_path / "b.txt", T[0], fmt="tum")
    names, got = read_poses(tmp_path / "b.txt")
    assert names == ["pose-000000"] and got.shape == (1, 4, 4)


def test_reads_comments_mixed_formats_and_tum_timestamps(tmp_path):
    p = tmp_path / "poses.txt"
    eye = " ".join(str(x) for x in np.eye(4).reshape(-1))
    p.write_text(
        "# header\n\n"
        f"{eye}   # trailing comment\n"
        "1305031102.175304 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n"
        f"named {eye}\n"
    )
    names, T = read_poses(p)
    assert names == ["pose-000000", "1305031102.175304", "named"]
    np.testing.assert_allclose(T[1, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[1, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_reorthonormalises_small_noise(tmp_path):
    T = random_poses(1)[0]
    T[:3, :3] += 1e-4 * np.random.default_rng(1).normal(size=(3, 3))  # like RedKitchen
    p = tmp_path / "p.txt"
    p.write_text(" ".join(repr(float(x)) for x in T.reshape(-1)) + "\n")
    _, got = read_poses(p)
    R = got[0, :3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("line, match", [
    ("1 2 3", "3 fields"),
    ("a b c d e f g h", "expected numbers"),
    ("x 1 2 3 nan 0 0 1", "NaN or inf"),
    ("x 1 2 3 0 0 0 0", "norm"),
    (" ".join(["2"] + ["0"] * 4 + ["2"] + ["0"] * 4 + ["2"] + ["0"] * 4 + ["1"]), "not a rotation"),
    (" ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0", "1", "0", "0", "1"]),
     "last row"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, match):
    p = tmp_path / "poses.txt"
    p.write_text("# ok\n" + line + "\n")
    with pytest.raises(ValueError, match=match) as e:
        read_poses(p)
    assert f"{p}:2" in str(e.value)


def test_duplicates_empty_missing(tmp_path):
    p = tmp_path / "dup.txt"
    p.write_text("a 0 0 0 0 0 0 1\na 1 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="duplicate"):
        read_poses(p)
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no poses"):
        read_poses(tmp_path / "empty.txt")
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_poses(tmp_path / "missing.txt")


def test_write_rejects_bad_input(tmp_path):
    T = random_poses(2)
    with pytest.raises(ValueError, match="fmt"):
        write_poses(tmp_path / "x.txt", T, fmt="json")
    with pytest.raises(ValueError, match="whitespace"):
        write_poses(tmp_path / "x.txt", T, ["a b", "c"])
    with pytest.raises(ValueError, match="2 poses"):
        write_poses(tmp_path / "x.txt", T, ["a"])
    with pytest.raises(ValueError, match="unique"):
        write_poses(tmp_path / "x.txt", T, ["a", "a"])
    bad = T.copy()
    bad[1, :3, :3] *= 2
    with pytest.raises(ValueError, match="pose 1"):
        write_poses(tmp_path / "x.txt", bad)
    assert not (tmp_path / "x.txt").exists()


def test_single_matrix_files(tmp_path):
    p = tmp_path / "frame-000000.pose.txt"
    np.savetxt(p, np.eye(4))
    np.testing.assert_array_equal(read_pose_matrix(p), np.eye(4))
    p.write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="4 numbers"):
        read_pose_matrix(p)
    k = tmp_path / "camera-intrinsics.txt"
    k.write_text("500 0 320\n0 500 inf\n0 0 1\n")
    with pytest.raises(ValueError, match=f"{k}:2.*NaN or inf"):
        read_matrix(k, (3, 3), what="intrinsics")


def _random_pose(rng):
    q = rng.normal(size=4)
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(q / np.linalg.norm(q))
    T[:3, 3] = rng.normal(size=3)
    return T


def test_transfer_poses_is_exact_for_a_rigid_change_of_world():
    rng = np.random.default_rng()
    src = np.stack([_random_pose(rng) for _ in range(6)])
    G = _random_pose(rng)
    cams = np.stack([_random_pose(rng) for _ in range(4)])
    np.testing.assert_allclose(transfer_poses(cams, src, G @ src), G @ cams, atol=1e-9)
    np.testing.assert_allclose(transfer_poses(cams[0], src, src), cams[0], atol=1e-12)  # same world: unchanged


def test_transfer_poses_takes_the_nearest_cameras_correction():
    src = np.stack([np.eye(4)] * 2)
    src[1, 0, 3] = 1.0  # two cameras 1 m apart along x
    dst = src.copy()
    dst[0, 1, 3] += 0.02  # the first moved 2 cm along y in the other world, the second 3 cm along z
    dst[1, 2, 3] += 0.03
    near0, near1 = np.eye(4), np.eye(4)
    near0[0, 3], near1[0, 3] = 0.1, 0.9
    out = transfer_poses(np.stack([near0, near1]), src, dst)
    np.testing.assert_allclose(out[0, :3, 3], [0.1, 0.02, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], [0.9, 0.0, 0.03], atol=1e-12)
    with pytest.raises(ValueError, match="same"):
        transfer_poses(near0, src, dst[:1])


def test_nearest_poses_orders_by_distance_plus_angle():
    def cam(x, yaw_deg):
        a = np.radians(yaw_deg)
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[0, 3] = x
        return T

    poses = np.stack([cam(0.3, 0), cam(0.05, 40), cam(0.1, 0), cam(0.0, 5)])
    assert nearest_poses(poses, cam(0.0, 0), 3).tolist() == [3, 2, 0]  # 40° weigh as 40 cm
    assert nearest_poses(poses, cam(0.0, 0), 3, deg_per_m=1e6).tolist() == [3, 1, 2]  # distance alone
