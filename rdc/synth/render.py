"""CPU rendering of a synthetic scene by ray casting (open3d) with bilinear texture lookup."""

from __future__ import annotations

import numba
import numpy as np
import open3d as o3d

from rdc.geometry.camera import CameraModel
from rdc.synth.scene import Scene

INVALID_ID = o3d.t.geometry.RaycastingScene.INVALID_ID


def _bilinear(texture: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The texture at texel coordinates (u, v), bilinear: columns wrap around (poles), rows clamp."""
    out = np.empty((len(u), texture.shape[2]), np.float64)
    _bilinear_into(texture, np.ascontiguousarray(u, np.float64), np.ascontiguousarray(v, np.float64), out)
    return out


@numba.njit(cache=True)
def _bilinear_into(texture, u, v, out):
    # one pass per point, the arithmetic (float64) in the order numpy's array form did it: the same bytes
    h, w = texture.shape[0], texture.shape[1]
    for i in range(len(u)):
        uu, vv = u[i] - 0.5, min(max(v[i] - 0.5, 0.0), h - 1.0)
        u0, v0 = np.int64(np.floor(uu)), np.int64(np.floor(vv))
        fu, fv = uu - u0, vv - v0
        u0w, u1w, v1 = u0 % w, (u0 + 1) % w, min(v0 + 1, h - 1)
        for c in range(out.shape[1]):
            top = texture[v0, u0w, c] * (1 - fu) + texture[v0, u1w, c] * fu
            bottom = texture[v1, u0w, c] * (1 - fu) + texture[v1, u1w, c] * fu
            out[i, c] = top * (1 - fv) + bottom * fv


class Renderer:
    def __init__(self, scene: Scene):
        self.scene = scene
        vertices, triangles, self.triangle_material, self.triangle_part = scene.arrays()
        a, b, c = (vertices[triangles[:, i]] for i in range(3))
        self.plane_normal = np.cross(b - a, c - a)
        self.plane_offset = np.einsum("ij,ij->i", self.plane_normal, a)
        self.raycaster = o3d.t.geometry.RaycastingScene()
        self.raycaster.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                     o3d.core.Tensor(triangles.astype(np.uint32)))
        self.shading = scene.shading()
        materials = scene.materials
        self.mat_origin = np.array([m.origin for m in materials])
        self.mat_u = np.array([m.u_axis for m in materials])
        self.mat_v = np.array([m.v_axis for m in materials])
        self.mat_texel = np.array([m.texel_m for m in materials])
        self.mat_texture = np.array([m.texture for m in materials])
        self.mat_u_offset = np.array([m.u_offset_px for m in materials])
        self._rays_cache: dict = {}

    def cast(self, origins: np.ndarray, directions: np.ndarray):
        """t along each direction (inf on a miss) and the triangle hit (INVALID_ID on a miss)."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        hits = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t_hit, triangle_ids = hits["t_hit"].numpy().astype(np.float64), hits["primitive_ids"].numpy()
        # Embree intersects in float32 (errors up to ~1e-4 m at grazing angles): redo the hit in
        # float64 against the plane of the triangle found, so the truth is exact.
        hit = np.flatnonzero(np.isfinite(t_hit) & (triangle_ids != INVALID_ID))
        normal = self.plane_normal[triangle_ids[hit]]
        t_hit[hit] = ((self.plane_offset[triangle_ids[hit]] - np.einsum("ij,ij->i", normal, origins[hit]))
                      / np.einsum("ij,ij->i", normal, directions[hit]))
        return t_hit, triangle_ids

    def colour(self, points: np.ndarray, triangle_ids: np.ndarray) -> np.ndarray:
        """Shaded RGB in [0, 1] of surface points on the given triangles."""
        material = self.triangle_material[triangle_ids]
        rel = points - self.mat_origin[material]
        texel = self.mat_texel[material]
        u = np.einsum("ij,ij->i", rel, self.mat_u[material]) / texel + self.mat_u_offset[material]
        v = np.einsum("ij,ij->i", rel, self.mat_v[material]) / texel
        texture_ids = self.mat_texture[material]
        rgb = np.empty((len(points), 3), np.float32)
        order = np.argsort(texture_ids, kind="stable")
        bounds = np.flatnonzero(np.diff(texture_ids[order])) + 1
        for chunk in np.split(order, bounds):
            if len(chunk):
                texture = self.scene.textures[texture_ids[chunk[0]]]
                rgb[chunk] = _bilinear(texture, u[chunk], v[chunk])
        return rgb * self.shading[triangle_ids][:, None]

    def render(self, camera: CameraModel, cam_from_world: np.ndarray):
        """(rgb uint8 (H, W, 3), depth_m float32 (H, W): camera-space z, inf where no surface)."""
        key = camera
        if key not in self._rays_cache:
            self._rays_cache[key] = camera.pixel_rays().reshape(-1, 3)
        rays_cam = self._rays_cache[key]
        rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
        center = -rotation.T @ translation
        directions = rays_cam @ rotation  # world directions whose camera-space z is 1
        t_hit, triangle_ids = self.cast(np.broadcast_to(center, directions.shape), directions)
        hit = np.isfinite(t_hit) & (triangle_ids != INVALID_ID)
        rgb = np.empty((len(t_hit), 3), np.float32)
        elevation = np.clip(rays_cam[~hit] @ rotation[:, 2] /  # sky: a smooth featureless gradient
                            np.linalg.norm(rays_cam[~hit], axis=1), -1, 1)
        rgb[~hit] = np.array([0.55, 0.7, 0.9]) + elevation[:, None] * np.array([-0.2, -0.15, 0.05])
        points = center + directions[hit] * t_hit[hit, None]
        rgb[hit] = self.colour(points, triangle_ids[hit])
        depth_m = np.where(hit, t_hit, np.inf).astype(np.float32)
        image = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
        return image.reshape(camera.height, camera.width, 3), depth_m.reshape(camera.height, camera.width)
