"""Rigid transforms (4, 4) float64 and the fits between matched point sets."""

from __future__ import annotations

import math

import numpy as np


def pose_matrix(numbers: list[float]) -> np.ndarray:
    """(4, 4) float64 from 16 numbers (row-major) or [x, y, z, yaw_deg] (a yaw about Z)."""
    a = np.asarray(numbers, np.float64)
    if a.size == 16:
        return a.reshape(4, 4).copy()
    x, y, z, yaw_deg = a
    T = yaw(math.radians(yaw_deg))
    T[:3, 3] = x, y, z
    return T


def yaw(angle: float) -> np.ndarray:
    """(4, 4) rotation by `angle` (radians) about Z."""
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """points (n, 3) -> (n, 3) float64 transformed by T (4, 4)."""
    return points @ T[:3, :3].T + T[:3, 3]


def twist(x: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from a 6-vector (rotation vector, translation)."""
    w, T = x[:3], np.eye(4)
    angle = float(np.linalg.norm(w))
    if angle > 0:
        k = w / angle
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
    T[:3, 3] = x[3:]
    return T


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rigid transforms (k, 4, 4) taking point sets a (k, m, 3) onto b (k, m, 3) in least squares."""
    ca, cb = a.mean(1), b.mean(1)
    H = np.einsum("kmi,kmj->kij", a - ca[:, None], b - cb[:, None])
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.transpose(Vt, (0, 2, 1)), np.transpose(U, (0, 2, 1))
    D = np.tile(np.eye(3), (len(a), 1, 1))
    D[:, 2, 2] = np.where(np.linalg.det(V @ Ut) < 0, -1.0, 1.0)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = V @ D @ Ut
    T[:, :3, 3] = cb - np.einsum("kij,kj->ki", T[:, :3, :3], ca)
    return T


def information(q: np.ndarray) -> np.ndarray:
    """(6, 6) information matrix of an alignment from its matched target points q (m, 3): the sum of
    G^T G with G = [[q]x^T | I], as open3d's get_information_matrix_from_point_clouds (rotation
    first), in closed form and summed in a fixed order."""
    s = q.sum(axis=0)
    cross = np.array([[0, -s[2], s[1]], [s[2], 0, -s[0]], [-s[1], s[0], 0]])
    info = np.zeros((6, 6))
    info[:3, :3] = np.einsum("ni,ni->", q, q) * np.eye(3) - np.einsum("ni,nj->ij", q, q)
    info[:3, 3:], info[3:, :3] = cross, cross.T
    info[3:, 3:] = len(q) * np.eye(3)
    return info


def rotation_deg(T: np.ndarray) -> float:
    """The angle of T's (4, 4) rotation, degrees."""
    return math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(T[:3, :3]) - 1) / 2))))


def distinct(Ts: list[np.ndarray], T: np.ndarray, angle_deg: float, shift: float) -> bool:
    """Whether T (4, 4) turns more than `angle_deg` or shifts more than `shift` from each of `Ts`."""
    return all(
        rotation_deg(np.linalg.inv(U) @ T) > angle_deg or np.linalg.norm(U[:3, 3] - T[:3, 3]) > shift
        for U in Ts
    )
