"""Shaded RGB, depth and person masks of a body in a textured environment.

World frame: y up; a ground plane at ``ground_y`` and a textured cylindrical wall of radius
``wall_radius`` around ``centre`` give the background photometric structure. Camera: OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emdb_core.body.skeleton import JOINT
from emdb_core.geometry.camera import pixel_rays
from emdb_core.geometry.mesh import vertex_normals
from emdb_core.render.rasterizer import rasterize

# body parts (SMPL joints of largest skinning weight) left bare and in shoes; the rest is clothed
BARE_PARTS = [JOINT[n] for n in ("head", "neck", "left_wrist", "right_wrist", "left_hand", "right_hand", "left_elbow",
                                 "right_elbow")]
FEET_PARTS = [JOINT[n] for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
LIGHT_DIR = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])


@dataclass
class Environment:
    ground_y: float
    centre: np.ndarray  # (2,) x, z of the wall cylinder's axis
    wall_radius: float = 7.0
    wall_height: float = 3.5
    seed: int = 0

    def colour(self, p: np.ndarray, on_ground: np.ndarray) -> np.ndarray:
        """Procedural texture (N, 3) in [0, 1] at world points ``p`` (N, 3)."""
        ph = self.seed * 0.37
        g_check = ((np.floor(p[:, 0] * 2) + np.floor(p[:, 2] * 2)) % 2)
        g_noise = 0.5 + 0.25 * np.sin(7.1 * p[:, 0] + ph) * np.sin(5.3 * p[:, 2] - ph)
        ground = np.stack([0.35 + 0.2 * g_check, 0.4 + 0.15 * g_noise, 0.3 + 0.1 * g_check], 1)
        ang = np.arctan2(p[:, 0] - self.centre[0], p[:, 2] - self.centre[1])
        stripes = 0.5 + 0.5 * np.sin(24 * ang + ph)
        band = 0.5 + 0.5 * np.sin(3.0 * p[:, 1] + 2 * ang)
        wall = np.stack([0.55 + 0.3 * stripes, 0.45 + 0.25 * band, 0.6 - 0.3 * stripes * band], 1)
        sky = np.tile([0.75, 0.85, 0.95], (len(p), 1))
        above = p[:, 1] - self.ground_y > self.wall_height
        col = np.where(on_ground[:, None], ground, np.where(above[:, None], sky, wall))
        return np.clip(col, 0, 1)

    def trace(self, c_world: np.ndarray, d_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hit distance along ``d_world`` (N, 3) (``t`` in units of d) and colour (N, 3)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = np.where(d_world[:, 1] < -1e-9, (self.ground_y - c_world[1]) / d_world[:, 1], np.inf)
        ox, oz = c_world[0] - self.centre[0], c_world[2] - self.centre[1]
        a = d_world[:, 0] ** 2 + d_world[:, 2] ** 2
        b = 2 * (ox * d_world[:, 0] + oz * d_world[:, 2])
        cc = ox ** 2 + oz ** 2 - self.wall_radius ** 2
        t_wall = (-b + np.sqrt(np.maximum(b * b - 4 * a * cc, 0))) / (2 * np.maximum(a, 1e-12))
        on_ground = t_ground < t_wall
        t = np.where(on_ground, t_ground, t_wall)
        return t, self.colour(c_world + t[:, None] * d_world, on_ground)


@dataclass
class View:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 camera z [m] of the nearest surface
    mask: np.ndarray  # (H, W) bool, person


def render_view(vertices_world: np.ndarray, faces: np.ndarray, vertex_colour: np.ndarray, env: Environment,
                K: np.ndarray, T_cam_world: np.ndarray, width: int, height: int) -> View:
    """Render the body (V, 3) with per-vertex colours (V, 3) over the environment."""
    p_cam = vertices_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    frags = rasterize(p_cam, faces, K, width, height)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays_cam = pixel_rays(K, u, v).reshape(-1, 3)
    R_world_cam = T_cam_world[:3, :3].T
    c_world = -R_world_cam @ T_cam_world[:3, 3]
    t_bg, col_bg = env.trace(c_world, rays_cam @ R_world_cam.T)
    rgb = col_bg.reshape(height, width, 3)
    depth = t_bg.reshape(height, width)
    m = frags.mask
    if m.any():
        n_pix = frags.interpolate(vertex_normals(vertices_world, faces), faces)[m]
        albedo = frags.interpolate(vertex_colour, faces)[m]
        shade = 0.35 + 0.65 * np.clip(n_pix @ LIGHT_DIR, 0, 1)
        rgb[m] = albedo * shade[:, None]
        depth[m] = frags.depth[m]
    return View((np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth.astype(np.float32), m)


def body_colours(weights: np.ndarray, rest_vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-vertex albedo (V, 3): shirt, trousers, skin, hair and shoes by body part, with stripes."""
    part = np.argmax(weights, axis=1)
    skin = np.array([0.85, 0.65, 0.5]) * rng.uniform(0.7, 1.05)
    shirt = rng.uniform(0.15, 0.9, size=3)
    trousers = rng.uniform(0.1, 0.5, size=3)
    col = np.tile(shirt, (len(part), 1))
    legs = [JOINT[n] for n in ("left_hip", "right_hip", "left_knee", "right_knee", "pelvis")]
    col[np.isin(part, legs)] = trousers
    col[np.isin(part, BARE_PARTS)] = skin
    col[np.isin(part, FEET_PARTS)] = [0.12, 0.12, 0.14]
    hair = (part == JOINT["head"]) & (rest_vertices[:, 1] > rest_vertices[:, 1].max() - 0.07)
    col[hair] = [0.2, 0.13, 0.08]
    stripes = np.isin(part, [JOINT[n] for n in ("spine1", "spine2", "spine3")]) & (
        np.sin(rest_vertices[:, 1] * 60) > 0.3
    )
    col[stripes] *= 0.6
    return col
