"""Camera-axis and rotation conventions, in one place.

Engine convention (everything inside MACE):
- camera-to-world poses ``c2w_44`` in **OpenCV camera axes**: x right, y down, z forward;
- intrinsics ``K_33`` in **OpenCV pixel convention**: the centre of the top-left pixel is (0, 0);
- quaternions are **w, x, y, z** (scalar first) unless a name says ``xyzw``.

Other conventions met at the borders:
- OpenGL / Blender / glTF / instant-ngp cameras: x right, y up, looking down -z;
- COLMAP / nerfstudio pixels: the centre of the top-left pixel is (0.5, 0.5).
"""
from __future__ import annotations

import numpy as np

#: Right-multiplying a camera-to-world matrix by this flips between OpenCV and OpenGL camera axes
#: (it is its own inverse).
CV_TO_GL_44 = np.diag([1.0, -1.0, -1.0, 1.0])

#: Added to an OpenCV principal point to get the COLMAP / nerfstudio one (and subtracted on reading).
COLMAP_PIXEL_OFFSET = 0.5


def c2w_opencv_to_opengl(c2w_44: np.ndarray) -> np.ndarray:
    """Camera-to-world with OpenCV camera axes -> the same camera with OpenGL axes (y up, -z forward)."""
    return np.asarray(c2w_44, dtype=np.float64) @ CV_TO_GL_44


def c2w_opengl_to_opencv(c2w_44: np.ndarray) -> np.ndarray:
    """Inverse of :func:`c2w_opencv_to_opengl`."""
    return np.asarray(c2w_44, dtype=np.float64) @ CV_TO_GL_44


def invert_rigid(T_44: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (R, t) -> (R^T, -R^T t), exact for orthonormal R."""
    T_44 = np.asarray(T_44, dtype=np.float64)
    R_33, t_3 = T_44[:3, :3], T_44[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R_33.T
    out[:3, 3] = -R_33.T @ t_3
    return out


def rigid_from_Rt(R_33: np.ndarray, t_3: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = R_33
    out[:3, 3] = t_3
    return out


def project_to_so3(R_33: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to ``R_33``, via SVD with the determinant fixed to +1."""
    U, _, Vt = np.linalg.svd(np.asarray(R_33, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_error(R_33: np.ndarray) -> float:
    """How far ``R_33`` is from a proper rotation: max |R^T R - I|, or inf when det <= 0 or non-finite."""
    R_33 = np.asarray(R_33, dtype=np.float64)
    if not np.all(np.isfinite(R_33)) or np.linalg.det(R_33) <= 0:
        return float("inf")
    return float(np.abs(R_33.T @ R_33 - np.eye(3)).max())


def quat_wxyz_to_matrix(q_4: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix. The quaternion is normalised first."""
    w, x, y, z = np.asarray(q_4, dtype=np.float64) / np.linalg.norm(q_4)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat_wxyz(R_33: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, stable)."""
    R = np.asarray(R_33, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def centred_intrinsics(f: float, width: int, height: int) -> np.ndarray:
    """Pinhole K with focal ``f`` px and the principal point at the image centre, (w - 1) / 2, (h - 1) / 2
    (OpenCV pixel convention: pixel centres at integers)."""
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)


def project_points(K_33: np.ndarray, c2w_44: np.ndarray, points_N3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (pixels_N2 in OpenCV pixel convention, depth_N = camera-frame z)."""
    return project_points_w2c(K_33, invert_rigid(c2w_44), points_N3)


def project_points_w2c(K_33: np.ndarray, w2c_44: np.ndarray, points_N3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``project_points`` for a world-to-camera pose (OpenCV axes), where the caller holds that one."""
    cam_N3 = np.asarray(points_N3, dtype=np.float64) @ w2c_44[:3, :3].T + w2c_44[:3, 3]
    uvw_N3 = cam_N3 @ np.asarray(K_33, dtype=np.float64).T
    return uvw_N3[:, :2] / uvw_N3[:, 2:3], cam_N3[:, 2]


def backproject_depth(K_33: np.ndarray, c2w_44: np.ndarray, pixels_N2: np.ndarray, depth_N: np.ndarray) -> np.ndarray:
    """Pixels (OpenCV convention) with planar depth z (camera-frame, same unit as the pose) -> world points."""
    pixels_N2 = np.asarray(pixels_N2, dtype=np.float64)
    ones_N1 = np.ones((pixels_N2.shape[0], 1))
    rays_N3 = np.concatenate([pixels_N2, ones_N1], axis=1) @ np.linalg.inv(K_33).T
    cam_N3 = rays_N3 * np.asarray(depth_N, dtype=np.float64)[:, None]
    c2w_44 = np.asarray(c2w_44, dtype=np.float64)
    return cam_N3 @ c2w_44[:3, :3].T + c2w_44[:3, 3]


def quat_multiply_wxyz(a_N4: np.ndarray, b_N4: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions, broadcast over leading axes
    (rotation by b first, then by a)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a_N4, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b_N4, dtype=np.float64), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def wxyz_to_xyzw(q_N4: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q_N4), -1, axis=-1)


def xyzw_to_wxyz(q_N4: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q_N4), 1, axis=-1)


#: Signed world axes a user can name as "up" (``--up``).
UP_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


def y_up_rotation(up: str) -> np.ndarray:
    """Proper rotation (3x3, entries 0/+-1) taking the engine world to a Y-up world (glTF, USD with
    upAxis Y): the named ``up`` axis goes to +Y. ``+z`` (Blender, the synthetic towns) gives the usual
    (x, y, z) -> (x, z, -y); ``-y`` (OpenCV-style worlds, y down) gives a half turn about x."""
    if up not in UP_AXES:
        raise ValueError(f"up axis must be one of {', '.join(UP_AXES)}, got {up!r}")
    u = np.array(UP_AXES[up], dtype=np.float64)
    Y = np.array([0.0, 1.0, 0.0])
    if np.allclose(u, Y):
        return np.eye(3)
    if np.allclose(u, -Y):
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(u, Y)  # a quarter turn about u x Y takes u to Y
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.round(np.eye(3) + K + K @ K)


#: Y-up world -> Z-up world, (x, y, z) -> (x, -z, y): Blender's glTF importer's conversion.
Z_FROM_Y_UP_33 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def z_up_rotation(up: str) -> np.ndarray:
    """Proper rotation (3x3, entries 0/+-1) taking the engine world to a Z-up world (Blender): the named
    ``up`` axis goes to +Z; ``+z`` gives the identity. The Z-up twin of :func:`y_up_rotation`."""
    return Z_FROM_Y_UP_33 @ y_up_rotation(up)


def estimate_up(c2w_N44: np.ndarray) -> str:
    """The signed world axis closest to "up" for cameras held roughly upright: minus the mean of their
    OpenCV y (down) axes. Used by ``--up auto``."""
    down_3 = np.asarray(c2w_N44, dtype=np.float64)[:, :3, 1].mean(axis=0)
    i = int(np.argmax(np.abs(down_3)))
    return ("-" if down_3[i] > 0 else "+") + "xyz"[i]
