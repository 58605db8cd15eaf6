import numpy as np

from export.conventions import (backproject_depth, c2w_opencv_to_opengl, c2w_opengl_to_opencv, invert_rigid,
                                matrix_to_quat_wxyz, project_points, project_points_w2c, project_to_so3,
                                quat_wxyz_to_matrix, rotation_error, UP_AXES, y_up_rotation, z_up_rotation)


def random_rotation(rng):
    q = rng.normal(size=4)
    return quat_wxyz_to_matrix(q / np.linalg.norm(q))


def test_quaternion_round_trip_and_w_first():
    rng = np.random.default_rng(0)
    for _ in range(200):
        R = random_rotation(rng)
        q = matrix_to_quat_wxyz(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(quat_wxyz_to_matrix(q), R, atol=1e-12)
    # 90 degrees about +z, w first: (cos 45, 0, 0, sin 45) maps x to y.
    R = quat_wxyz_to_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])


def test_opencv_opengl_axes():
    c2w = np.eye(4)
    c2w[:3, 3] = [1, 2, 3]
    gl = c2w_opencv_to_opengl(c2w)
    # OpenCV looks down +z; the same camera in OpenGL axes looks down its -z.
    assert np.allclose(gl[:3, :3] @ [0, 0, -1], c2w[:3, :3] @ [0, 0, 1])
    assert np.allclose(gl[:3, :3] @ [0, 1, 0], c2w[:3, :3] @ [0, -1, 0])  # up vs down
    assert np.allclose(c2w_opengl_to_opencv(gl), c2w)


def test_project_backproject_inverse():
    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = random_rotation(rng)
    c2w[:3, 3] = rng.normal(size=3)
    pix = rng.uniform(0, 640, size=(50, 2))
    z = rng.uniform(1, 50, size=50)
    X = backproject_depth(K, c2w, pix, z)
    pix2, z2 = project_points(K, c2w, X)
    assert np.allclose(pix2, pix, atol=1e-8) and np.allclose(z2, z, atol=1e-8)
    assert np.allclose(invert_rigid(invert_rigid(c2w)), c2w)
    pix3, z3 = project_points_w2c(K, invert_rigid(c2w), X)  # the world-to-camera form, same pixels
    assert np.allclose(pix3, pix, atol=1e-8) and np.allclose(z3, z, atol=1e-8)


def test_rotation_checks():
    rng = np.random.default_rng(2)
    R = random_rotation(rng)
    assert rotation_error(R) < 1e-12
    assert rotation_error(R * 1.01) > 1e-3
    assert rotation_error(-R) == float("inf")  # reflection
    assert np.allclose(project_to_so3(R + 1e-4 * rng.normal(size=(3, 3))), R, atol=1e-3)


def test_up_axis_rotations_stand_every_axis_up():
    """Blender (Z-up) and glTF / USD (Y-up) views of a world whose up is any signed axis: that axis goes to
    +Z / +Y by a proper rotation; +z is Blender's own (identity), and the Z-up view is the Y-up one turned
    as Blender's glTF importer turns it."""
    for up, u in UP_AXES.items():
        for R, target in ((z_up_rotation(up), [0, 0, 1]), (y_up_rotation(up), [0, 1, 0])):
            assert np.allclose(R @ u, target) and np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert np.allclose(z_up_rotation(up), np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]) @ y_up_rotation(up))
    assert np.array_equal(z_up_rotation("+z"), np.eye(3))
    assert np.array_equal(z_up_rotation("-z"), np.diag([1.0, -1.0, -1.0]))  # Strecha: a half turn about x
