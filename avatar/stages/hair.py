"""The head beyond the face: skull and hair volume from the person's silhouette, for avatars
whose surface is the fitted body (busts, and whole bodies built without the body network).

The fit's clothing offsets follow the silhouette only where the surface is seen edge-on, so
the hair round the head's outline in the photo becomes a thin rim in the image plane: from the
side the head is the body model's bald skull, with the ears flared out into fins where the
offsets pushed them towards the hair's outline. This stage replaces the offsets of the head by
one hair shell, decided by what the photo shows:

1. **Skull and centre**: the naked fitted body, its head replaced by the placed face model's
   head where a face is fitted (:func:`fitted_skull`: the body's head is sized by the body
   fit and can stand centimetres above or inside the photo's head; the face model's belongs
   to the face). ``c`` is the middle of that head's box (vertices skinned to the head).
2. **Rim thickness** per image direction: along rays from ``c``'s pixel, in :data:`BINS` bins
   of angle, how far the person's mask reaches beyond the naked head's outline (stopping where
   another part of the fitted body starts, so a raised hand or the shoulders are not hair),
   in metres (pixels / the camera's scale); negative, down to ``-max_shrink``, where the
   photo's head is narrower than the skull. Only directions up to :data:`LOWEST_DEGREES` from
   straight up are read (the neck and what hangs over the shoulders stay the offsets');
   a ray that leaves the photo before leaving the mask is unknown and takes its measured
   neighbours' value. The profile is median-filtered and smoothed over neighbouring bins and
   capped at ``max_thickness``.
3. **Shell**: each head vertex moves radially from ``c`` by a thickness that depends on its
   direction ``u`` only: the rim thickness at its image angle, weighted by ``|u_xy|^2`` (how
   nearly the camera sees that direction edge-on), plus the mean thickness of the upper half
   of the outline weighted by the rest (the back of the head, which the photo cannot show, and
   the crown). On the face (the face region's weight, when a face is fused) the thickness is 0:
   the fused face keeps its place. The shell fades out for directions pointing below the
   centre (:data:`NAPE_FADE`). Vertices of head skin weight at least :data:`BLEND_WEIGHTS` [1]
   take the new head, those below [0] keep their own; on the neck between, the change is the
   harmonic fill of the two (no ledge where the face model's head or the hair ends).

A displacement ``T(u) u`` that depends only on the direction from ``c`` maps every ray
``r -> r + T(u)`` one-to-one, so the shell cannot fold the surface or make it intersect itself;
hat brims ride on it rather than stretching. Under thick hair what stands out of the skull's
smooth radius ``s(u)`` (:func:`skull_radius`: the ears) is pressed into the shell, ``r -> r +
T(u) - (1 - k) max(r - s(u), 0)`` with ``k`` from 1 (no hair) down to :data:`EAR_SHARE`
(``HairConfig.ear_cover`` of hair or more): its slope in ``r`` stays positive, so each ray
is still mapped one-to-one. On the outline (``|u_xy| = 1``) the thickness is the measured
one, so the front silhouette still matches the photo.

Frames: world metres, +Y up, the camera looking down -Z (:class:`~avatar.geometry.camera.Camera`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from avatar.geometry.mesh import harmonic_fill
from avatar.geometry.raster import face_id_buffer
from avatar.geometry.sampling import smoothstep

#: angle bins round the head's centre in the image
BINS = 90
#: directions read from the silhouette: up to this many degrees from straight up (90: the
#: ears' height; beyond, down to the jaw on either side)
LOWEST_DEGREES = 125.0
#: the rim thickness tapers to 0 over the last this many degrees before :data:`LOWEST_DEGREES`
TAPER_DEGREES = 25.0
#: skin weight of the head's bones above which a vertex counts as the head (the centre, the
#: outline)
HEAD_CORE = 0.9
#: the shell thins to nothing for directions pointing down from the centre: none below the
#: first vertical component of ``u``, full above the second (the nape, under the jaw)
NAPE_FADE = (-0.75, -0.25)
#: head skin weights over which a vertex goes from keeping its shape to taking the new head's
#: (the face model's head reaches down to a head weight of ~0.1-0.25 on the neck)
BLEND_WEIGHTS = (0.25, 0.9)
#: what stands out of the skull (the ears) keeps this share of its height under hair as thick
#: as ``ear_cover`` (:class:`~avatar.config.HairConfig`) or more
EAR_SHARE = 0.15
#: the skull's radius per direction from the centre: a low percentile of the head's radii in
#: bins of this many degrees (longitude about +Y, latitude), smoothed over the bins
SKULL_BIN_DEGREES = 10.0
SKULL_PERCENTILE = 10.0


@dataclass(frozen=True, eq=False)
class HairShell:
    """The shell the stage applied.

    Attributes:
        vertices: (N, 3) float32 world metres, the surface's vertices with the head's offsets
            replaced by the shell (the other vertices unchanged).
        centre: (3,) the head's centre ``c`` (world metres).
        thickness: (BINS,) float64 metres, the rim thickness per image angle (bin ``k`` at
            ``(k + 0.5) * 360 / BINS`` degrees counter-clockwise from the image's +x, as seen;
            0 for the directions not read).
        measured: (BINS,) bool, the bins read from the silhouette (not cut by the photo's
            frame, not below :data:`LOWEST_DEGREES`).
        stats: the figures the report carries (centimetres, seconds).
    """

    vertices: np.ndarray
    centre: np.ndarray
    thickness: np.ndarray
    measured: np.ndarray
    stats: dict = field(default_factory=dict)

    def report(self) -> dict:
        return dict(self.stats)


def head_weights(skin_indices: np.ndarray, skin_weights: np.ndarray, parents: np.ndarray,
                 head: int) -> np.ndarray:
    """(N,) float64 each vertex's skin weight on the head bone and the bones below it.

    Args:
        skin_indices, skin_weights: (N, K) the body model's skinning.
        parents: (J,) parent bone index, -1 for the root. head: the head bone's index.
    """
    parents = np.asarray(parents, np.int64)
    below = np.zeros(len(parents), bool)
    for j in range(len(parents)):
        k = j
        while k >= 0 and not below[j]:
            below[j] = k == head
            k = parents[k]
    return (np.asarray(skin_weights, np.float64) * below[np.asarray(skin_indices)]).sum(axis=1)


def head_blend(head: np.ndarray) -> np.ndarray:
    """(N,) float64 how much of the head's new shape a vertex takes: 0 up to a head skin weight
    of :data:`BLEND_WEIGHTS` [0], 1 from [1], smooth between (the neck keeps its own)."""
    return smoothstep(np.asarray(head, np.float64), *BLEND_WEIGHTS)


def fitted_skull(naked: np.ndarray, head: np.ndarray, placed: np.ndarray | None = None,
                 body_vertex: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float64 the skull the shell is laid on: the naked fitted body, with its head
    replaced by the placed face model's head where a face is fitted.

    The body's head is sized by the body fit (its height, its proportions) and can stand a few
    centimetres above or inside the photo's head; the face model's head is fitted to the
    face's 478 landmarks, so its skull is the one that belongs to that face.

    Args:
        naked: (N, 3) world metres. head: (N,) head skin weight (:func:`head_weights`).
        placed: (Vh, 3) the placed face model's head-surface vertices (world metres), or None.
        body_vertex: (Vh,) int the body vertex of each (:attr:`FaceModel.body_vertex`).
    """
    skull = np.array(naked, np.float64)
    if placed is not None:
        bv = np.asarray(body_vertex, np.int64)
        wb = head_blend(head)[bv][:, None]
        skull[bv] += wb * (np.asarray(placed, np.float64) - skull[bv])
    return skull


def _ray_exits(inside: np.ndarray, origin: np.ndarray, directions: np.ndarray,
               length: float, step: float = 0.5, start: np.ndarray | float = 0.0):
    """Along rays from ``origin`` (2,) pixels in ``directions`` (K, 2) unit (x right, y down):
    (K,) distance in pixels of the first sample outside ``inside`` (H, W) bool at or beyond
    ``start`` (scalar or (K,) pixels; nearer samples count as inside), and (K,) bool whether
    the ray left the image first (the distance is then where it left)."""
    h, w = inside.shape
    t = np.arange(0.0, length + step, step)
    pts = origin[None, None, :] + t[None, :, None] * directions[:, None, :]  # (K, S, 2)
    x = np.floor(pts[..., 0]).astype(np.int64)
    y = np.floor(pts[..., 1]).astype(np.int64)
    in_image = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    hit = np.zeros(x.shape, bool)
    hit[in_image] = inside[y[in_image], x[in_image]]
    hit |= t[None, :] < np.reshape(np.asarray(start, np.float64), (-1, 1))
    out = ~hit
    first = np.where(out.any(axis=1), out.argmax(axis=1), len(t) - 1)
    rows = np.arange(len(directions))
    cut = ~in_image[rows, first]
    return t[first], cut


def _circular_median(x: np.ndarray, valid: np.ndarray, half: int) -> np.ndarray:
    """Median of the valid entries within ``half`` bins either side (circular); NaN where none."""
    n = len(x)
    out = np.full(n, np.nan)
    for k in range(n):
        idx = np.arange(k - half, k + half + 1) % n
        vals = x[idx][valid[idx]]
        if len(vals):
            out[k] = np.median(vals)
    return out


def _fill_circular(x: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Linear interpolation of the unknown entries between the known ones, round the circle."""
    n = len(x)
    if known.all() or not known.any():
        return np.where(known, x, 0.0)
    idx = np.flatnonzero(known)
    pos = np.concatenate((idx - n, idx, idx + n)).astype(np.float64)
    vals = np.tile(x[idx], 3)
    return np.interp(np.arange(n, dtype=np.float64), pos, vals)


def _lon_lat(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (N, 3) -> longitude about +Y in [0, 2 pi) and latitude in [-pi/2, pi/2]."""
    lon = np.mod(np.arctan2(u[:, 0], u[:, 2]), 2 * np.pi)
    lat = np.arcsin(np.clip(u[:, 1], -1.0, 1.0))
    return lon, lat


def skull_radius(u_head: np.ndarray, r_head: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The skull's radius from the head's centre in the directions ``u`` (N, 3): a smooth
    function of the direction alone, below what stands out of the skull (ears).

    Args:
        u_head: (M, 3) unit directions of the head's vertices from the centre; r_head: (M,)
            their radii (metres).
        u: (N, 3) unit directions to read it at.

    Returns:
        (N,) metres: per bin of :data:`SKULL_BIN_DEGREES` (longitude, latitude) the
        :data:`SKULL_PERCENTILE` percentile of the radii, empty bins filled from their
        neighbours, smoothed over the bins, read bilinearly (longitude wraps round).
    """
    n_lon = int(round(360.0 / SKULL_BIN_DEGREES))
    n_lat = int(round(180.0 / SKULL_BIN_DEGREES))
    lon, lat = _lon_lat(u_head)
    i = np.minimum((lon / (2 * np.pi) * n_lon).astype(np.int64), n_lon - 1)
    j = np.minimum(((lat + np.pi / 2) / np.pi * n_lat).astype(np.int64), n_lat - 1)
    grid = np.full((n_lat, n_lon), np.nan)
    key = j * n_lon + i
    order = np.lexsort((r_head, key))  # by bin, then by radius
    keys, starts, counts = np.unique(key[order], return_index=True, return_counts=True)
    # each bin's percentile, interpolated between its sorted radii as np.percentile does
    at = starts + (counts - 1) * (SKULL_PERCENTILE / 100.0)
    below = np.floor(at).astype(np.int64)
    above = np.minimum(below + 1, starts + counts - 1)
    sorted_r = r_head[order]
    grid.flat[keys] = sorted_r[below] + (at - below) * (sorted_r[above] - sorted_r[below])
    if np.isnan(grid).all():
        return np.full(len(u), np.inf)
    while np.isnan(grid).any():  # empty bins: the mean of their filled neighbours
        known = ~np.isnan(grid)
        vals = np.where(known, grid, 0.0)
        total, count = np.zeros_like(vals), np.zeros_like(vals)
        for dj, di in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            total += np.roll(np.roll(vals, dj, 0), di, 1) * _rows_ok(n_lat, dj)[:, None]
            count += np.roll(np.roll(known, dj, 0), di, 1) * _rows_ok(n_lat, dj)[:, None]
        grid = np.where(known | (count == 0), grid, total / np.maximum(count, 1))
    # (1, 2, 1) / 4 along the longitude (round the head) and the latitude (the poles' rows
    # taken again beyond them)
    grid = 0.25 * np.roll(grid, 1, 1) + 0.5 * grid + 0.25 * np.roll(grid, -1, 1)
    grid = (0.25 * np.vstack((grid[:1], grid[:-1])) + 0.5 * grid
            + 0.25 * np.vstack((grid[1:], grid[-1:])))
    lon, lat = _lon_lat(u)
    x = lon / (2 * np.pi) * n_lon - 0.5
    y = np.clip((lat + np.pi / 2) / np.pi * n_lat - 0.5, 0, n_lat - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.minimum(np.floor(y).astype(np.int64), n_lat - 2)
    fx, fy = x - x0, y - y0
    x0, x1 = x0 % n_lon, (x0 + 1) % n_lon
    return ((1 - fy) * ((1 - fx) * grid[y0, x0] + fx * grid[y0, x1])
            + fy * ((1 - fx) * grid[y0 + 1, x0] + fx * grid[y0 + 1, x1]))


def _rows_ok(n_rows: int, shift: int) -> np.ndarray:
    """(n_rows,) 1 where a roll of the rows by ``shift`` brought a real neighbour (latitude
    does not wrap), 0 on the row that came round from the other pole."""
    ok = np.ones(n_rows)
    ok[0 if shift > 0 else -1] = 0.0
    return ok


def hair_shell(skull: np.ndarray, dressed: np.ndarray, faces: np.ndarray, head: np.ndarray,
               mask: np.ndarray, camera, face_weight: np.ndarray | None = None,
               max_thickness: float = 0.10, max_shrink: float = 0.015,
               ear_cover: float = 0.02) -> HairShell:
    """The hair shell of a fitted head (see the module docstring).

    Args:
        skull: (N, 3) the fitted body without clothing offsets, its head the face's
            (:func:`fitted_skull`); dressed: (N, 3) the fitted body with the offsets (world
            metres; the same topology).
        faces: (F, 3) int triangles of that topology.
        head: (N,) float head skin weight per vertex (:func:`head_weights`).
        mask: (H, W) bool the person's silhouette in the photo.
        camera: the fit's orthographic camera (``project``, ``scale``).
        face_weight: (N,) float in [0, 1], the fused face's region weight per vertex (1 on the
            face), or None (no face is fused: the whole head takes the shell).
        max_thickness: metres, the most the shell adds anywhere.
        max_shrink: metres, the most the shell takes away where the photo's head is narrower
            than the skull (the outline; the mean thickness the back and the crown take is
            never negative).
        ear_cover: metres: under a shell this thick or more, what stands out of the skull's
            smooth radius (:func:`skull_radius`; the ears) is pressed into the hair down to
            :data:`EAR_SHARE` of its height, under thinner hair proportionally less; 0: off.

    Returns:
        :class:`HairShell`.
    """
    t0 = time.perf_counter()
    naked = np.asarray(skull, np.float64)
    dressed = np.asarray(dressed, np.float64)
    faces = np.asarray(faces, np.int64)
    head = np.clip(np.asarray(head, np.float64), 0.0, 1.0)
    core = head > HEAD_CORE
    lo, hi = naked[core].min(axis=0), naked[core].max(axis=0)
    centre = (lo + hi) / 2
    scale = float(camera.scale)

    # 2. Rim thickness per image angle.
    h, w = mask.shape
    px = camera.project(naked)
    is_head = head[faces].mean(axis=1) > 0.5
    ids = face_id_buffer(px[faces], w, h)
    covered = ids >= 0
    head_raster = covered & is_head[np.maximum(ids, 0)]
    other_raster = covered & ~is_head[np.maximum(ids, 0)]
    origin = camera.project(centre[None])[0]
    angles = (np.arange(BINS) + 0.5) * (2 * np.pi / BINS)
    dirs = np.stack((np.cos(angles), -np.sin(angles)), axis=1)  # image x right, y down
    from_up = np.degrees(np.abs(np.angle(np.exp(1j * (angles - np.pi / 2)))))
    read = from_up <= LOWEST_DEGREES
    radius_px = 0.5 * float(np.max(hi - lo)) * scale
    length = radius_px + max_thickness * scale + 2.0
    oy, ox = int(np.floor(origin[1])), int(np.floor(origin[0]))
    inside_photo = 0 <= ox < w and 0 <= oy < h
    measured = np.zeros(BINS, bool)
    raw = np.zeros(BINS)
    if inside_photo and mask[oy, ox]:
        r_head, head_cut = _ray_exits(head_raster, origin, dirs, length)
        # holes of the mask inside the head (glare, glasses) are not its outline
        r_mask, mask_cut = _ray_exits(mask, origin, dirs, length, start=0.6 * r_head)
        # where another part of the body starts beyond the head's outline, the hair stops
        r_other, _ = _ray_exits(~other_raster, origin, dirs, length, start=r_head)
        reach = np.minimum(r_mask, r_other)
        measured = read & ~head_cut & ~(mask_cut & (r_mask <= r_other))
        raw = np.clip(reach - r_head, -max_shrink * scale, max_thickness * scale) / scale
    thickness = np.zeros(BINS)
    if measured.any():
        med = _circular_median(raw, measured, 2)
        filled = _fill_circular(np.nan_to_num(med), np.isfinite(med) & read)
        kernel = np.exp(-0.5 * (np.arange(-3, 4) / 1.5) ** 2)
        kernel /= kernel.sum()
        padded = np.concatenate((filled[-3:], filled, filled[:3]))
        thickness = np.convolve(padded, kernel, mode="valid")
        taper = 1.0 - smoothstep(from_up, LOWEST_DEGREES - TAPER_DEGREES, LOWEST_DEGREES)
        thickness = np.clip(thickness, -max_shrink, max_thickness) * taper
    upper = from_up <= 90.0
    # the back and the crown, which the photo cannot show, never shrink
    mean_upper = max(float(thickness[upper].mean()), 0.0) if upper.any() else 0.0

    # 3. The shell.
    rel = naked - centre
    r = np.linalg.norm(rel, axis=1)
    u = rel / np.maximum(r, 1e-9)[:, None]
    edge_on = u[:, 0] ** 2 + u[:, 1] ** 2
    theta = np.mod(np.arctan2(u[:, 1], u[:, 0]), 2 * np.pi)
    pos = theta / (2 * np.pi / BINS) - 0.5
    k0 = np.floor(pos).astype(np.int64)
    frac = pos - k0
    rim = (1 - frac) * thickness[k0 % BINS] + frac * thickness[(k0 + 1) % BINS]
    shell_t = (edge_on * rim + (1 - edge_on) * mean_upper) * smoothstep(u[:, 1], *NAPE_FADE)
    if face_weight is not None:
        shell_t = shell_t * (1.0 - np.clip(np.asarray(face_weight, np.float64), 0.0, 1.0))
    # Under thick hair what stands out of the skull's smooth radius (the ears) is pressed into
    # the shell: along each ray r -> r + t - (1 - keep) max(r - skull, 0), still one-to-one.
    pressed = np.zeros(len(r))
    if ear_cover > 0:
        skull_r = skull_radius(u[core], r[core], u)
        cover = smoothstep(shell_t, 0.0, ear_cover)
        pressed = (1.0 - EAR_SHARE) * cover * np.maximum(r - skull_r, 0.0)
    target = naked + (shell_t - pressed)[:, None] * u
    # The head (skin weight >= BLEND_WEIGHTS[1]) takes the target, the body below
    # BLEND_WEIGHTS[0] keeps its own; between, on the neck, the change is harmonic (no ledge
    # where the face model's head or the hair ends).
    lo_w, hi_w = BLEND_WEIGHTS
    change = np.where((head >= hi_w)[:, None], target - dressed, 0.0)
    change = harmonic_fill(faces, change, (head > lo_w) & (head < hi_w))
    out = dressed + change

    def mean_cm(sel):
        return round(float(thickness[sel].mean()) * 100, 2) if sel.any() else None

    top = from_up <= 30.0
    stats = {"thickness_cm": {"top": mean_cm(measured & top),
                              "sides": mean_cm(measured & ~top & (from_up <= 100.0)),
                              "back_and_crown": round(mean_upper * 100, 2),
                              "max": round(float(thickness.max()) * 100, 2),
                              "min": round(float(thickness.min()) * 100, 2)},
             "bins_read": int(read.sum()), "bins_measured": int(measured.sum()),
             "moved_vertices": int((np.linalg.norm(change, axis=1) > 1e-4).sum()),
             "seconds": round(time.perf_counter() - t0, 4)}
    return HairShell(vertices=out.astype(np.float32), centre=centre, thickness=thickness,
                     measured=measured, stats=stats)


def shelled_surface(surface, fit, model, mask: np.ndarray, face=None, face_model=None,
                    max_thickness: float = 0.10, max_shrink: float = 0.015,
                    ear_cover: float = 0.02):
    """The hair stage on the fitted body's :class:`~avatar.records.Surface` (the body model's
    topology, before the face is fused).

    Args:
        surface: :func:`~avatar.stages.fit.body_surface` of ``fit``.
        fit: the :class:`~avatar.fitting.body.BodyFit` (world frame; ``body_vertices`` the
            naked body, None when the fit made no offsets).
        model: its body model (:class:`~avatar.body.arrays.BodyArrays`).
        mask: (H, W) bool the person's silhouette.
        face: the :class:`~avatar.stages.face.FaceStage` or None (no face fitted).
        face_model: the :class:`~avatar.face.model.FaceModel` when ``face`` is given.
        max_thickness, max_shrink, ear_cover: metres (:class:`~avatar.config.HairConfig`).

    Returns:
        (the surface with the new head, :class:`HairShell`).
    """
    from dataclasses import replace

    head = head_weights(model.skin_indices, model.skin_weights, model.bone_parents,
                        model.bone("head"))
    naked = fit.vertices if fit.body_vertices is None else fit.body_vertices
    face_weight = placed = body_vertex = None
    if face is not None:
        body_vertex = np.asarray(face_model.body_vertex, np.int64)
        placed = face.placed.vertices[:len(body_vertex)]
        face_weight = np.zeros(len(naked))
        face_weight[body_vertex] = face.placed.region
    skull = fitted_skull(naked, head, placed, body_vertex)
    shell = hair_shell(skull, surface.vertices, surface.faces, head, mask, fit.camera,
                       face_weight, max_thickness, max_shrink, ear_cover)
    return replace(surface, vertices=shell.vertices), shell
