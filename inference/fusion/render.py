"""Pictures of a map: the labelled mesh ray cast on the CPU (Open3D `RaycastingScene`) from a
few viewpoints, in the paper's class colours (`hw.classes`) or the image colour.

Viewpoints (`map_views`):

- ``scope``: the chunk's middle camera pose with a 90° field of view — what the arthroscope saw;

and around the map's centre c (the median vertex), at a distance that fits 75 % of its
vertices into a 60° field of view:

- ``above``: along the map's normal axis n (its least principal axis, turned towards the
  cameras), looking down at c;
- ``tilt x`` / ``tilt y``: n tilted by 45° towards the map's first / second principal axes.

Shading is a head light: brightness 0.3 + 0.7·|cos| of the angle between ray and face normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from hw.classes import CLASS_COLOURS_BGR, CLASS_NAMES
from hw.sim.motion import look_at
from inference.fusion.errors import FusionUsageError
from inference.fusion.types import LabelledGeometry

CLASS_RGB = np.ascontiguousarray(CLASS_COLOURS_BGR[:, ::-1])
BACKGROUND_RGB = (40, 40, 40)
SCOPE_FOV_DEG = 90.0
ORBIT_FOV_DEG = 60.0


def class_rgb(labels: np.ndarray) -> np.ndarray:
    """The class colours (N, 3) uint8 RGB of labels (N,); unknown classes are white."""
    table = np.vstack([CLASS_RGB, np.full((256 - len(CLASS_RGB), 3), 255, np.uint8)])
    return table[np.asarray(labels, np.uint8)]


@dataclass(frozen=True)
class View:
    """A named viewpoint: `T_world_view`, an OpenCV camera pose (4×4, mm), and its horizontal
    field of view."""

    name: str
    T_world_view: np.ndarray
    fov_deg: float = ORBIT_FOV_DEG


def map_views(mesh: LabelledGeometry, T_world_cams: np.ndarray) -> list[View]:
    """The viewpoints of the module docstring for `mesh`, seen by cameras `T_world_cams`
    (n, 4, 4)."""
    if not len(mesh):
        raise FusionUsageError("map_views needs a map with vertices")
    vertices = mesh.vertices.astype(np.float64)
    centre = np.median(vertices, axis=0)
    radius = max(float(np.percentile(np.linalg.norm(vertices - centre, axis=1), 75)), 1.0)
    distance = 1.15 * radius / np.tan(np.radians(ORBIT_FOV_DEG / 2))
    _, axes = np.linalg.eigh(np.cov((vertices - centre).T))  # ascending variance
    normal, second, first = axes[:, 0], axes[:, 1], axes[:, 2]
    poses = np.asarray(T_world_cams)
    middle = poses[len(poses) // 2]
    if np.dot(poses[:, :3, 3].mean(axis=0) - centre, normal) < 0:
        normal = -normal
    up = -middle[:3, 1]  # the scope's image up

    def view(name: str, direction: np.ndarray) -> View:
        eye = centre + distance * direction / np.linalg.norm(direction)
        try:
            return View(name, look_at(eye, centre, up))
        except ValueError:  # looking along `up`: any other up will do
            return View(name, look_at(eye, centre, first))

    tilt = np.radians(45.0)
    return [
        View("scope", middle, SCOPE_FOV_DEG),
        view("above", normal),
        view("tilt x", np.cos(tilt) * normal + np.sin(tilt) * first),
        view("tilt y", np.cos(tilt) * normal + np.sin(tilt) * second),
    ]


def render_view(mesh: LabelledGeometry, scene: o3d.t.geometry.RaycastingScene, view: View,
                size: tuple[int, int], colour: str) -> np.ndarray:  # fmt: skip
    """One view (H, W, 3) uint8 RGB of `mesh` (already in `scene`), coloured by "class" (the
    label of the hit triangle's nearest corner) or by "image" colour (interpolated)."""
    w, h = size
    f = w / 2 / np.tan(np.radians(view.fov_deg / 2))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(np.linalg.inv(
        view.T_world_view)), w, h)  # fmt: skip
    hits = scene.cast_rays(rays)
    hit = np.isfinite(hits["t_hit"].numpy())
    image = np.empty((h, w, 3), np.uint8)
    image[:] = BACKGROUND_RGB
    if not hit.any() or mesh.triangles is None:
        return image
    triangle = mesh.triangles[hits["primitive_ids"].numpy()[hit].astype(np.int64)]
    uv = hits["primitive_uvs"].numpy()[hit]
    barycentric = np.column_stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
    if colour == "class":
        nearest = triangle[np.arange(len(triangle)), np.argmax(barycentric, axis=1)]
        rgb = class_rgb(mesh.labels[nearest]).astype(np.float32)
    elif colour == "image":
        rgb = np.einsum("nk,nkc->nc", barycentric, mesh.colours[triangle].astype(np.float32))
    else:
        raise FusionUsageError(f"colour must be 'class' or 'image', got {colour!r}")
    direction = rays.numpy()[..., 3:][hit]
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    normal = hits["primitive_normals"].numpy()[hit]
    shade = 0.3 + 0.7 * np.abs(np.sum(direction * normal, axis=1))
    image[hit] = np.clip(rgb * shade[:, None], 0, 255).astype(np.uint8)
    return image


def render_map(mesh: LabelledGeometry, T_world_cams: np.ndarray, size: tuple[int, int] = (320, 320),
               colour: str = "class", title: str = "") -> np.ndarray:  # fmt: skip
    """The views of `map_views` side by side, captioned, with a class legend below: one
    (H, W, 3) uint8 RGB picture."""
    scene = o3d.t.geometry.RaycastingScene()
    if mesh.triangles is not None and len(mesh.triangles):
        scene.add_triangles(o3d.core.Tensor(mesh.vertices),
                            o3d.core.Tensor(mesh.triangles.astype(np.uint32)))  # fmt: skip
    views = map_views(mesh, T_world_cams)
    tiles = []
    for view in views:
        tile = render_view(mesh, scene, view, size, colour)
        cv2.putText(tile, view.name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                    cv2.LINE_AA)  # fmt: skip
        tiles.append(tile)
    picture = np.hstack(tiles)
    legend = np.zeros((34, picture.shape[1], 3), np.uint8)
    x = 8
    if title:
        cv2.putText(legend, title, (x, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                    cv2.LINE_AA)  # fmt: skip
        x += 12 * len(title) + 16
    if colour == "class":
        for label, name in enumerate(CLASS_NAMES):
            cv2.rectangle(legend, (x, 9), (x + 16, 25), tuple(int(c) for c in CLASS_RGB[label]),
                          -1)  # fmt: skip
            cv2.putText(legend, name, (x + 22, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
            x += 30 + 11 * len(name)
    return np.vstack([picture, legend])
