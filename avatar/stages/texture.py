"""Texture: the photo projected onto the visible surface, the unseen side filled, baked to UVs.

Seen texels take the photo's colour where the fitted camera sees them (front-facing, nearest
surface, inside the person's mask). Unseen texels take, in order: the photo colour at their
projection when it falls on the person (the front colour seen through the body, a plausible
back for clothes), else the mean colour of their body part. The back of the head takes the
mean colour of the top of the head (hair or scalp), not the face.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from avatar.config import TextureConfig
from avatar.body.rig import Skeleton
from avatar.geometry.raster import depth_buffer, rasterize
from avatar.records import AvatarMesh, Surface


@dataclass(frozen=True)
class Texture:
    """A baked texture.

    Attributes:
        image: (S, S, 3) uint8 RGB, row 0 at the top (glTF convention).
        uv: (T, 2) float32 texture coordinates, glTF convention (origin top-left, v down).
        face_uv: (F, 3) int64 indices into ``uv`` per face corner.
        seen_fraction: fraction of the surface's texels that the photo shows.
        seconds: wall time.
    """

    image: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    seen_fraction: float
    seconds: float


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear colour at pixel positions (u, v) (pixel-corner origin), edges clamped.

    image: (H, W, 3) uint8; u, v: (N,) float. Returns (N, 3) float32.
    """
    n = len(u)
    cols = 4096  # cv2.remap maps must be under 32767 on each side: sample as a 2D sheet
    rows = max(1, -(-n // cols))
    mapx = np.zeros(rows * cols, np.float32)
    mapy = np.zeros(rows * cols, np.float32)
    mapx[:n], mapy[:n] = np.asarray(u) - 0.5, np.asarray(v) - 0.5
    out = cv2.remap(image, mapx.reshape(rows, cols), mapy.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n].astype(np.float32)


@dataclass(frozen=True)
class UVLayout:
    """The rasterised UV layout of a mesh at one texture size (a per-topology constant).

    Attributes:
        texel: (N,) int64 flat texel index covered by a face.
        face: (N,) int64 the covering face.
        bary: (N, 3) float32 barycentric coordinates of the texel centre in that face.
        gutter_source: (S*S,) int64 for every texel, the nearest covered texel (itself if
            covered); used to grow colours across UV seams so filtering never reads black.
    """

    texel: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    gutter_source: np.ndarray


def uv_layout(uv: np.ndarray, face_uv: np.ndarray, size: int) -> UVLayout:
    """Rasterise a UV layout (v up, OpenGL convention) into a ``size`` x ``size`` texture."""
    uv_px = np.stack((uv[:, 0] * size, (1.0 - uv[:, 1]) * size), axis=1)
    texel, face, bary = rasterize(uv_px[face_uv], size, size)
    empty = np.ones(size * size, np.uint8)
    empty[texel] = 0
    _, labels = cv2.distanceTransformWithLabels(empty.reshape(size, size), cv2.DIST_L2, 3,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    # Map each label (a connected zero pixel) back to its flat index.
    label_of_texel = labels.ravel()[texel]
    source_of_label = np.zeros(labels.max() + 1, np.int64)
    source_of_label[label_of_texel] = texel
    return UVLayout(texel=texel, face=face, bary=bary.astype(np.float32),
                    gutter_source=source_of_label[labels.ravel()])


_LAYOUTS: dict = {}


def _cached_layout(uv: np.ndarray, face_uv: np.ndarray, size: int) -> UVLayout:
    key = (size, len(uv), len(face_uv), hash(face_uv[:64].tobytes()), hash(uv[:64].tobytes()))
    if key not in _LAYOUTS:
        _LAYOUTS.clear()  # one topology at a time: keep memory bounded
        _LAYOUTS[key] = uv_layout(uv, face_uv, size)
    return _LAYOUTS[key]


def bake_texture(rgb: np.ndarray, mask: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                 uv: np.ndarray, face_uv: np.ndarray, face_part: np.ndarray, camera,
                 head_part: int | None = None, config: TextureConfig = TextureConfig()) -> Texture:
    """Bake the photo into a UV texture.

    Args:
        rgb: (H, W, 3) uint8 photo.
        mask: (H, W) bool person silhouette.
        vertices: (V, 3) world metres (posed, as the camera saw them).
        faces: (F, 3) int64.
        uv: (T, 2) float texture coordinates with v up (OpenGL, as Anny ships them).
        face_uv: (F, 3) int64 into ``uv``.
        face_part: (F,) int body-part label per face (for region means).
        camera: the fit's orthographic camera (``project``, ``scale``, ``width``, ``height``).
        head_part: the part label of the head, whose unseen back takes the crown's colour.
        config: :class:`~avatar.config.TextureConfig`.

    Returns:
        :class:`Texture`.
    """
    start = time.perf_counter()
    size = config.size
    h, w = mask.shape
    layout = _cached_layout(uv, face_uv, size)
    texel, face, bary = layout.texel, layout.face, layout.bary
    tri = vertices[faces[face]]
    points = (tri * bary[:, :, None]).sum(axis=1)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    normal_z = np.cross(e1, e2)[:, 2] / (np.linalg.norm(np.cross(e1, e2), axis=1) + 1e-12)

    proj = camera.project(points)
    vproj = camera.project(vertices)
    depth = depth_buffer(vproj, vertices[:, 2].astype(np.float64), faces, w, h)
    ui = np.clip(proj[:, 0].astype(np.int64), 0, w - 1)
    vi = np.clip(proj[:, 1].astype(np.int64), 0, h - 1)
    in_frame = (proj[:, 0] >= 0) & (proj[:, 0] < w) & (proj[:, 1] >= 0) & (proj[:, 1] < h)
    on_person = in_frame & mask[vi, ui]
    tol = 0.01  # metres: texels within 1 cm of the nearest surface count as visible
    seen = on_person & (normal_z > 0.15) & (points[:, 2] >= depth[vi, ui] - tol)

    colours = np.zeros((len(texel), 3), np.float32)
    colours[on_person] = _sample(rgb, proj[on_person, 0], proj[on_person, 1])
    # Region means of the seen colours, per body part (global mean as the last resort).
    parts = face_part[face]
    global_mean = colours[seen].mean(axis=0) if seen.any() else np.full(3, 128.0, np.float32)
    n_parts = int(face_part.max()) + 1
    sums = np.zeros((n_parts, 3))
    np.add.at(sums, parts[seen], colours[seen])
    counts = np.bincount(parts[seen], minlength=n_parts)[:, None]
    part_mean = np.where(counts > 0, sums / np.maximum(counts, 1), global_mean)
    unseen = ~seen
    fill = part_mean[parts]
    use_projection = unseen & on_person
    if config.back_fill == "mean":
        use_projection[:] = False
    colours[unseen & ~use_projection] = fill[unseen & ~use_projection]
    if head_part is not None:
        head = parts == head_part
        if (head & seen).any():
            y = points[:, 1]
            top = y[head].max() - 0.3 * np.ptp(y[head])
            crown = head & seen & (y >= top)
            crown_colour = colours[crown].mean(axis=0) if crown.any() else part_mean[head_part]
            back_head = head & unseen
            colours[back_head] = crown_colour

    image = np.zeros((size * size, 3), np.float32)
    image[texel] = colours
    image = np.clip(image[layout.gutter_source], 0, 255).astype(np.uint8).reshape(size, size, 3)
    gl_uv = np.stack((uv[:, 0], 1.0 - uv[:, 1]), axis=1).astype(np.float32)
    return Texture(image=image, uv=gl_uv, face_uv=face_uv, seen_fraction=float(seen.mean()),
                   seconds=time.perf_counter() - start)


def textured_mesh(rgb: np.ndarray, mask: np.ndarray, surface: Surface, skeleton: Skeleton,
                  camera, head_part: int | None = None,
                  config: TextureConfig = TextureConfig()) -> tuple[AvatarMesh, Texture]:
    """The texture stage: the photo baked into the surface's UV layout (:func:`bake_texture`),
    and the avatar mesh as exported (UVs in glTF's convention, v down).

    Returns:
        (:class:`~avatar.records.AvatarMesh`, :class:`Texture`).
    """
    texture = bake_texture(rgb, mask, surface.vertices, surface.faces, surface.uv,
                           surface.face_uv, surface.face_part, camera, head_part=head_part,
                           config=config)
    mesh = AvatarMesh(vertices=surface.vertices, faces=surface.faces, uv=texture.uv,
                      face_uv=texture.face_uv, texture=texture.image, skeleton=skeleton,
                      joints=surface.joints, weights=surface.weights,
                      morph_names=surface.morph_names, morph_deltas=surface.morph_deltas)
    return mesh, texture
