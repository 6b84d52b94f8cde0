"""The verify stage: the avatar checked and seen as a user sees it.

Mesh invariants (:func:`avatar.geometry.mesh.mesh_checks`: closed, edge-manifold, finite; and
the genus, :func:`avatar.geometry.topology.genus`: 0 for a person without tunnels) and
the silhouette agreement of the avatar seen through the photo's camera with the person's mask;
at render level "all" also pyrender renders of the textured and shaded avatar (front through the
photo's camera, side, back; with a face, the head from the front, at 3/4 and in profile).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from avatar.config import RenderConfig
from avatar.errors import MeshError
from avatar.geometry.mesh import mesh_checks
from avatar.geometry.topology import genus
from avatar.records import AvatarMesh


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


@dataclass(frozen=True, eq=False)
class Verification:
    """What the verify stage found.

    Attributes:
        checks: :func:`~avatar.geometry.mesh.mesh_checks` of the avatar, and ``genus``
            (:func:`~avatar.geometry.topology.genus`; handles summed over components).
        renders: name -> (H, W, 3) uint8 image (empty when renders are off).
        silhouette_iou: of the front render against the person's mask, or None (no renders).
    """

    checks: dict
    renders: dict = field(default_factory=dict)
    silhouette_iou: float | None = None


def verify(mesh: AvatarMesh, camera, rgb: np.ndarray, mask: np.ndarray, placed_face=None,
           config: RenderConfig = RenderConfig(),
           normal_maps: np.ndarray | None = None) -> Verification:
    """Check the avatar and render it.

    Args:
        mesh: the avatar. camera: the build's camera (:class:`~avatar.geometry.camera.Camera`).
        rgb: (H, W, 3) uint8 the processed photo; mask: (H, W) bool the person's mask.
        placed_face: the :class:`~avatar.stages.fuse.PlacedFace` (face renders), or None.
        config: :class:`~avatar.config.RenderConfig`.
        normal_maps: (6, h, w) the body network's predicted front and back normal maps, or
            None; at level "all" drawn as ``normal_maps`` (:func:`normal_maps_render`).

    Raises:
        MeshError: the mesh is not finite, closed and non-empty (nothing may be written).
        RenderError: the renderer failed.
    """
    checks = mesh_checks(mesh.vertices, mesh.faces)
    if not (checks["finite"] and checks["watertight"] and checks["faces"] > 0):
        raise MeshError(f"the avatar mesh failed its checks ({checks}); nothing was written")
    checks["genus"] = genus(mesh.faces)
    if not config.enabled:
        return Verification(checks=checks)
    if config.level == "check":
        front_mask = silhouette(mesh, camera)
        tint = np.broadcast_to(np.array([60, 190, 255], np.uint8), rgb.shape)
        return Verification(checks=checks, renders={"overlay": _overlay(rgb, tint, front_mask)},
                            silhouette_iou=silhouette_iou(front_mask, mask))
    renders, front_mask = _renders(mesh, camera, rgb, config.size)
    if placed_face is not None:
        renders.update(_face_renders(mesh, placed_face, config.size))
    if normal_maps is not None:
        renders["normal_maps"] = normal_maps_render(normal_maps)
    return Verification(checks=checks, renders=renders,
                        silhouette_iou=silhouette_iou(front_mask, mask))


def _overlay(rgb: np.ndarray, colour: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    out[mask] = 0.4 * out[mask] + 0.6 * colour[mask]
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    out[edge] = (255, 64, 32)
    return out.astype(np.uint8)


def silhouette(mesh: AvatarMesh, camera) -> np.ndarray:
    """(H, W) bool: the pixels the avatar covers through the build's camera (rasterised by
    :func:`avatar.geometry.raster.face_id_buffer`, no OpenGL)."""
    from avatar.geometry.raster import face_id_buffer

    tri = camera.project(mesh.vertices)[mesh.faces]
    return face_id_buffer(tri, camera.width, camera.height) >= 0


def _renders(mesh: AvatarMesh, camera, rgb, size: int):
    """Front (photo camera), side and back views, textured and shaded, plus the overlay.

    Returns (name -> (H, W, 3) uint8 image, front mask (H, W) bool at the photo's size).
    """
    from avatar.render import camera_view, get_renderer, look_from

    source, uv, faces = mesh.split_by_uv()
    verts = mesh.vertices[source]
    r = get_renderer()
    view, xmag, ymag = camera_view(camera)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    centre = (lo + hi) / 2
    half = 0.55 * float(np.max(hi - lo))
    square = (size, size)
    (front, front_mask, _), side, back = r.render_views(
        verts, faces, [(view, xmag, ymag, (camera.width, camera.height)),
                       (look_from(centre, 90), half, half, square),
                       (look_from(centre, 180), half, half, square)],
        uv=uv, texture=mesh.texture, encode=False)
    shaded_front, shaded_side = r.render_views(
        mesh.vertices, mesh.faces, [(look_from(centre, 0), half, half, square),
                                    (look_from(centre, 90), half, half, square)], flat=False,
        lighting="studio")
    out = {"front": front, "overlay": _overlay(rgb, front, front_mask), "side": side[0],
           "back": back[0], "front_shaded": shaded_front[0], "side_shaded": shaded_side[0]}
    return out, front_mask


def _face_renders(mesh: AvatarMesh, placed, size: int) -> dict:
    """The fused head, textured, from the front, at 3/4 (45 degrees) and in profile (90), and
    shaded from the front with the ``jawOpen`` morph target at weight 1 (if exported)."""
    from avatar.render import get_renderer, look_from

    source, uv, faces = mesh.split_by_uv()
    lo, hi = placed.vertices.min(axis=0), placed.vertices.max(axis=0)
    centre = (lo + hi) / 2
    half = 0.6 * float(np.max(hi - lo))
    square = (size, size)
    r = get_renderer()
    views = [(look_from(centre, yaw), half, half, square) for yaw in (0, 45, 90)]
    out = {}
    for label, (img, _, _) in zip(("face_front", "face_34", "face_profile"),
                                  r.render_views(mesh.vertices[source], faces, views, uv=uv,
                                                 texture=mesh.texture, encode=False)):
        out[label] = img
    if "jawOpen" in mesh.morph_names:
        opened = mesh.vertices + mesh.morph_deltas[list(mesh.morph_names).index("jawOpen")]
        pair = r.render_views(mesh.vertices, mesh.faces, views[:1], flat=False,
                              lighting="studio") + \
            r.render_views(opened, mesh.faces, views[:1], flat=False, lighting="studio")
        out["face_jaw_open"] = np.concatenate([p[0] for p in pair], axis=1)
    return out


def normal_maps_render(maps: np.ndarray, scale: int = 2) -> np.ndarray:
    """The body network's predicted normal maps as one picture: front | back.

    Args:
        maps: (6, h, w) float32 world normals, front (0-2) and back (3-5); zero where none.
        scale: each map pixel drawn ``scale`` x ``scale``.

    Returns:
        (h * scale, 2 * w * scale, 3) uint8, RGB = (n + 1) / 2 (so +X red, +Y green, +Z blue;
        mid-grey where the maps are empty).
    """
    maps = np.asarray(maps, np.float32)
    if maps.ndim != 3 or maps.shape[0] != 6:
        raise ValueError(f"normal maps of shape (6, h, w) expected, got {maps.shape}")
    pair = np.concatenate((maps[:3], maps[3:]), axis=2).transpose(1, 2, 0)
    img = np.clip(np.round((pair + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)

