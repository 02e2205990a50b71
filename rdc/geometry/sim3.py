"""Similarity transforms (scale, rotation, translation): x -> scale * R @ x + t."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sim3:
    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> "Sim3":
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> "Sim3":
        matrix = np.asarray(matrix, float)
        linear = matrix[:3, :3]
        scale = float(np.cbrt(np.linalg.det(linear)))
        return cls(scale, linear / scale, matrix[:3, 3].copy())

    def matrix(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.scale * self.rotation
        out[:3, 3] = self.translation
        return out

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def inverse(self) -> "Sim3":
        rotation = self.rotation.T
        return Sim3(1.0 / self.scale, rotation, -rotation @ self.translation / self.scale)

    def compose(self, other: "Sim3") -> "Sim3":
        """self after other."""
        return Sim3(self.scale * other.scale, self.rotation @ other.rotation,
                    self.scale * self.rotation @ other.translation + self.translation)

    def transform_cam_from_world(self, cam_from_world: np.ndarray) -> np.ndarray:
        """The pose of the same camera in the new world (new = self(old)), metric scale preserved."""
        rotation = cam_from_world[:3, :3] @ self.rotation.T
        center_old = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
        center = self.apply(center_old)
        return np.hstack([rotation, (-rotation @ center)[:, None]])


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity with target ~ sim.apply(source) (Umeyama 1991)."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    covariance = xt.T @ xs / len(source)
    u, d, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / xs.var(axis=0).sum()) if with_scale else 1.0
    return Sim3(scale, rotation, mu_t - scale * rotation @ mu_s)
