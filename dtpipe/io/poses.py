"""Sensor poses as files store them: quaternion and translation <-> (4, 4) rigid transforms."""

from __future__ import annotations

import numpy as np


def pose_from_quaternion(q_wxyz, translation) -> np.ndarray:
    """(4, 4) float64 rigid transform from a quaternion (w, x, y, z), normalised here, and (3,) t."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    pose = np.eye(4)
    pose[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    pose[:3, 3] = translation
    return pose


def quaternion_from_pose(pose: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Unit quaternion (4,) (w, x, y, z) with w >= 0 and translation (3,) of a (4, 4) pose.

    None gives the identity. Uses Shepperd's method, stable for every rotation.
    """
    if pose is None:
        return np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    r = np.asarray(pose, dtype=np.float64)[:3, :3]
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return (q if q[0] >= 0 else -q), np.array(pose, dtype=np.float64)[:3, 3].copy()


def pose_or_none(pose: np.ndarray) -> np.ndarray | None:
    """`pose`, or None when it is the identity (files write an identity pose to mean "none")."""
    return None if np.allclose(pose, np.eye(4), rtol=0, atol=1e-12) else pose
