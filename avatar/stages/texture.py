"""Texture: the photo projected onto the visible surface, the rest completed, baked to UVs.

Every texel gets a weight for how well the photo shows it (:func:`seen_weight`): visible from
the fitted camera (the nearest surface, inside the person's mask), facing it (the weight falls
off towards grazing angles, where one pixel smears over a long strip of surface) and away from
the silhouette's edge (where pixels mix the person with the background). Its colour is the
photo's blended with a completion by that weight, so that what the photo shows is kept and
what it shows badly or not at all never takes a streak or the front seen through the body.
Where a texel is visible but seen badly (grazing, by the edge) the completion is the photo's
colour averaged over the person's pixels round it (:func:`_masked_blur`); where it is hidden,
the region's completion below.

The completion (``back_fill="completed"``, :func:`completion_colours`) works per body region
(:func:`texture_regions`: head, neck, torso, hips, and each side's upper arm, forearm, hand,
thigh, shin, foot). A region's well-seen colours are averaged (trimmed) in bands along the
region's long axis, so a shirt over trousers or a sleeve ending at the elbow carries round to
the back. The torso and hips are banded together in height (a hem on the front is at the same
height on the back, whichever part lies there), and where a band's sides show another garment
than its middle (an open jacket over a shirt, a collar), the back takes the sides' colour. A
region the photo does not show takes its left/right twin's bands, else its
neighbour's (a forearm its upper arm's, a shin its thigh's); a region outside the photo takes
neutral clothing (trousers, shoes; the top's colour for the arms) or the skin tone of the face
(hands, neck): never a naked body that the photo did not show. The head's unseen texels take
the crown's colour (hair or scalp) at the top and back, and the face's skin on the lower front
and the sides: the skin the photo shows well, carried smoothly over the head
(:func:`head_skin_field`), so the side of a face continues the cheek where the photo stops.
:attr:`Texture.regions` says which regions were seen and where the others' colours came from.

``back_fill="projected"`` (the photo colour at the projection of every texel on the person,
the front seen through the body) and ``"mean"`` (each part's mean) are the earlier rules, kept
to compare against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from avatar.config import TextureConfig
from avatar.body.rig import Skeleton
from avatar.geometry.mesh import harmonic_fill, neighbour_average, vertex_normals
from avatar.geometry.raster import depth_buffer, rasterize
from avatar.records import AvatarMesh, Surface


@dataclass(frozen=True)
class Texture:
    """A baked texture.

    Attributes:
        image: (S, S, 3) uint8 RGB, row 0 at the top (glTF convention).
        uv: (T, 2) float32 texture coordinates, glTF convention (origin top-left, v down).
        face_uv: (F, 3) int64 indices into ``uv`` per face corner.
        seen_fraction: fraction of the surface's texels that the photo shows well (weight
            >= 0.5 with ``completed``).
        regions: region name -> {``seen``, ``source``} (:func:`completion_colours`); empty
            for the earlier fills.
        seconds: wall time.
        layers: with ``bake_texture(parts=True)``, the bake's layers as (S, S, C) float32
            images laid out as :attr:`image` (row 0 at the top): ``photo`` (the photo's colour
            where the texel projects onto the person), ``weight`` (:func:`seen_weight`),
            ``fill`` (the completion), ``covered`` (1 where a face covers the texel) and
            ``points`` (world metres); None otherwise.
    """

    image: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    seen_fraction: float
    regions: dict
    seconds: float
    layers: dict | None = None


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
    return _with_gutters(*_covered(uv, face_uv, size), size)


def _covered(uv: np.ndarray, face_uv: np.ndarray, size: int):
    """The texels the faces cover: texel (N,) flat index, face (N,) int64 into ``face_uv``,
    bary (N, 3) float32 (UVs with v up; texel rows from the top)."""
    uv_px = np.stack((uv[:, 0] * size, (1.0 - uv[:, 1]) * size), axis=1)
    texel, face, bary = rasterize(uv_px[face_uv], size, size)
    return texel, face, bary.astype(np.float32)


def _with_gutters(texel: np.ndarray, face: np.ndarray, bary: np.ndarray,
                  size: int) -> UVLayout:
    """The layout of the covered texels, with every texel's nearest covered one."""
    empty = np.ones(size * size, np.uint8)
    empty[texel] = 0
    _, labels = cv2.distanceTransformWithLabels(empty.reshape(size, size), cv2.DIST_L2, 3,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    # Map each label (a connected zero pixel) back to its flat index.
    label_of_texel = labels.ravel()[texel]
    source_of_label = np.zeros(labels.max() + 1, np.int64)
    source_of_label[label_of_texel] = texel
    return UVLayout(texel=texel, face=face, bary=bary,
                    gutter_source=source_of_label[labels.ravel()])


#: The format of the stored layouts (:func:`stored_layout`); another format makes other files.
LAYOUT_FORMAT = 1


def _digest(*arrays: np.ndarray) -> str:
    import hashlib

    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


_STORED: dict = {}


def stored_layout(uv: np.ndarray, face_uv: np.ndarray,
                  size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The covered texels of a layout that many builds share (the body model's): made once,
    then read from the toolkit's cache folder (``$AVATAR_CACHE_DIR``; 3, 13 and 50 MB at 512,
    1024 and 2048 texels) and kept in memory.

    A file that cannot be read is made again; one that cannot be written is not kept (a
    warning says so, and the build goes on: the file saves time, nothing else).

    Returns:
        texel (N,) int64 flat texel index, face (N,) int64 into ``face_uv``, bary (N, 3)
        float32: as :func:`uv_layout`, without the gutters.
    """
    import logging
    import zipfile

    from avatar.body.arrays import cache_root, write_npz_atomically
    from avatar.errors import DependencyError

    key = _digest(np.asarray([LAYOUT_FORMAT, size]), np.asarray(uv, np.float32),
                  np.asarray(face_uv, np.int64))
    path = cache_root() / f"uv_layout_{size}_{key[:20]}.npz"
    if path in _STORED:
        return _STORED[path]
    log = logging.getLogger(__name__)
    found = None
    if path.is_file():
        try:
            with np.load(path) as z:
                found = (z["texel"].astype(np.int64), z["face"].astype(np.int64),
                         z["bary"].astype(np.float32))
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            log.warning("the stored UV layout %s cannot be read (%s): making it again", path, exc)
    if found is None:
        found = texel, face, bary = _covered(uv, face_uv, size)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_npz_atomically(path, {"texel": texel.astype(np.int32),
                                        "face": face.astype(np.int32), "bary": bary},
                                 what="the body model's UV layout")
        except (OSError, DependencyError) as exc:
            log.warning("the body model's UV layout is not kept (%s): each build makes it "
                        "again (about 0.2 s)", exc)
    _STORED.clear()  # one base layout at a time: keep memory bounded
    _STORED[path] = found
    return found


def subset_layout(uv: np.ndarray, face_uv: np.ndarray, size: int,
                  base_face_uv: np.ndarray) -> UVLayout:
    """The layout of a mesh whose faces are, most of them, faces of a base mesh with the same
    UVs (a bust or an upper body cut from the body model, its caps added): the base's stored
    texels (:func:`stored_layout`) of the faces kept, the other faces rasterised alone.

    A texel two faces cover goes to the later of them in the base's order (a face not in the
    base: in this mesh's order), as :func:`uv_layout`'s painter's order does; a texel that in
    the base went to a face no longer there is a gutter texel here (along the cut only), where
    :func:`uv_layout` would give it to a kept face that touches it.

    Args:
        uv: (T, 2) UVs with v up, the base's. face_uv: (F, 3) int. size: texels per side.
        base_face_uv: (F0, 3) int, the base mesh's.
    """
    face_uv = np.asarray(face_uv, np.int64)
    base_face_uv = np.asarray(base_face_uv, np.int64)
    if len(uv) >= 1 << 21:  # the rows' keys below pack three indices of 21 bits
        return uv_layout(uv, face_uv, size)

    def keys(rows):
        return (rows[:, 0] << 42) | (rows[:, 1] << 21) | rows[:, 2]

    base_keys = keys(base_face_uv)
    order = np.argsort(base_keys, kind="stable")
    sorted_keys = base_keys[order]
    mine = keys(face_uv)
    at = np.minimum(np.searchsorted(sorted_keys, mine), len(order) - 1)
    found = sorted_keys[at] == mine
    row = np.where(found, order[at], -1)  # (F,) the base face of each face, -1: none

    texel, base_face, bary = stored_layout(uv, base_face_uv, size)
    new_of_base = np.full(len(base_face_uv), -1, np.int64)
    mine_found = np.flatnonzero(found)
    # Faces with the same UV corners as one base face: the later takes its texels.
    np.maximum.at(new_of_base, row[mine_found], mine_found)
    face = new_of_base[base_face]
    # Per texel, its row in the rows below (-1: not covered).
    slot = np.full(size * size, -1, np.int64)
    slot[texel[face >= 0]] = np.flatnonzero(face >= 0)
    extra = np.flatnonzero(~found)
    if len(extra):
        t2, f2, b2 = _covered(uv, face_uv[extra], size)
        f2 = extra[f2]
        held = slot[t2]
        wins = (held < 0) | (f2 > face[np.maximum(held, 0)])  # the later face takes a texel
        slot[t2[wins]] = len(face) + np.flatnonzero(wins)
        face = np.concatenate((face, f2))
        bary = np.concatenate((bary, b2))
    texel = np.flatnonzero(slot >= 0)
    rows = slot[texel]
    return _with_gutters(texel, face[rows], bary[rows], size)


_LAYOUTS: dict = {}


def _cached_layout(uv: np.ndarray, face_uv: np.ndarray, size: int,
                   base_face_uv: np.ndarray | None = None) -> UVLayout:
    key = (size, _digest(np.asarray(uv, np.float32), np.asarray(face_uv, np.int64)),
           None if base_face_uv is None else _digest(np.asarray(base_face_uv, np.int64)))
    if key not in _LAYOUTS:
        _LAYOUTS.clear()  # one topology at a time: keep memory bounded
        _LAYOUTS[key] = uv_layout(uv, face_uv, size) if base_face_uv is None else \
            subset_layout(uv, face_uv, size, base_face_uv)
    return _LAYOUTS[key]


#: Texture regions by bone-label prefix (the body model's bones, e.g. ``upperarm02.L``).
_REGION_KINDS = (("head", "head"), ("neck", "neck"), ("spine", "torso"), ("clavicle", "torso"),
                 ("shoulder", "torso"), ("pelvis", "hips"), ("upperarm", "upperarm"),
                 ("lowerarm", "lowerarm"), ("wrist", "hand"), ("finger", "hand"),
                 ("metacarpal", "hand"), ("upperleg", "upperleg"), ("lowerleg", "lowerleg"),
                 ("foot", "foot"), ("toe", "foot"))
#: Where an unseen region's colours come from after its left/right twin, in order.
_NEIGHBOURS = {"upperarm": ("torso",), "lowerarm": ("upperarm", "torso"), "hand": (),
               "upperleg": ("hips",), "lowerleg": ("upperleg", "hips"), "foot": (),
               "hips": ("upperleg", "lowerleg"), "torso": (), "neck": (), "other": ("torso",)}
#: sRGB colours of what nothing in the photo shows: neutral clothing, shoes, a mid skin tone.
DEFAULT_COLOURS = {"torso": (112, 112, 116), "upperarm": (112, 112, 116),
                   "lowerarm": (112, 112, 116), "hips": (62, 66, 78), "upperleg": (62, 66, 78),
                   "lowerleg": (62, 66, 78), "foot": (38, 38, 42), "head": (58, 44, 36),
                   "skin": (196, 150, 128), "other": (112, 112, 116)}
#: Regions whose default is the skin tone (from the face when it is seen).
_SKIN_KINDS = ("hand", "neck")
#: Regions that take the torso's colour when they are outside the photo (sleeves).
_SLEEVE_KINDS = ("upperarm", "lowerarm")
#: Region kinds without a side: one region each, banded straight down the body.
_UNSIDED = ("head", "neck", "torso", "hips", "other")
#: Regions banded together, in height, as one: the first is the group's
_TRUNK = ("torso", "hips")
BANDS = 12  #: bands along each region's long axis
_MIN_SEEN = 0.02  #: a region counts as seen when this share of its texels is well seen


def texture_regions(part_labels) -> tuple[np.ndarray, tuple[str, ...]]:
    """Group body parts into texture regions.

    Args:
        part_labels: the label of each part (the body model's bone labels).

    Returns:
        (region of each part (P,) int64, region names): a region is a kind (head, neck,
        torso, hips, upperarm, lowerarm, hand, upperleg, lowerleg, foot, other) with the side
        (``.L``/``.R``) for the limbs.
    """
    names: list[str] = []
    region = np.zeros(len(part_labels), np.int64)
    for i, label in enumerate(part_labels):
        kind = next((k for prefix, k in _REGION_KINDS if str(label).startswith(prefix)), "other")
        side = str(label).rsplit(".", 1)[-1] if "." in str(label) else ""
        name = f"{kind}.{side}" if side in ("L", "R") and kind not in _UNSIDED else kind
        if name not in names:
            names.append(name)
        region[i] = names.index(name)
    return region, tuple(names)


def _smoothstep(x, lo: float, hi: float) -> np.ndarray:
    t = np.clip((np.asarray(x, np.float32) - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def seen_weight(visible: np.ndarray, normal_z: np.ndarray, edge_px: np.ndarray,
                edge_scale_px: float, facing: tuple[float, float] = TextureConfig.facing
                ) -> np.ndarray:
    """How well the photo shows each texel, in [0, 1] (N,) float32.

    Args:
        visible: (N,) bool, the texel is the nearest surface at its pixel, inside the mask;
            or float in [0, 1], how surely it is (:func:`visibility`).
        normal_z: (N,) the surface normal's component toward the camera (1: facing it).
        facing: the ramp's (low, high), numbers or (N,) arrays (per texel).
        edge_px: (N,) distance of the texel's pixel to the nearest background pixel.
        edge_scale_px: the distance from the silhouette's edge at which the weight is full.

    The weight is 0 below ``normal_z`` = ``facing[0]`` (the surface turns away), full from
    ``facing[1]`` (0.3: 73 degrees from the view direction), and rises from the edge to
    ``edge_scale_px`` inside.
    """
    facing = _smoothstep(normal_z, facing[0], facing[1])
    inside = _smoothstep(edge_px, 0.25 * edge_scale_px, edge_scale_px)
    return (np.asarray(visible, np.float32) * facing * inside).astype(np.float32)


#: metres behind the nearest surface at a texel's pixel: full visibility up to the first
#: value (depth-buffer tolerance), none beyond the second (the far side of a limb or torso)
VISIBLE_GAP_M = (0.01, 0.04)


def visibility(on_person: np.ndarray, depth_gap: np.ndarray) -> np.ndarray:
    """How surely each texel is what the photo shows at its pixel, in [0, 1] (N,) float32:
    ``on_person`` (N,) bool (its pixel is inside the mask) and ``depth_gap`` (N,) metres
    behind the nearest surface there, full to :data:`VISIBLE_GAP_M` [0], none from [1]
    (a fold just behind a sleeve's edge keeps the photo's colour, the back of the body
    never does)."""
    lo, hi = VISIBLE_GAP_M
    return np.where(on_person, 1.0 - _smoothstep(depth_gap, lo, hi), 0.0).astype(np.float32)


def _trimmed_means(keys: np.ndarray, colours: np.ndarray, n: int):
    """Per-key mean colour of ``colours`` (N, 3) over ``keys`` (N,) in [0, n), recomputed
    without the samples farther from the first mean than 1.5 x the key's mean distance (a
    logo on a shirt does not tint its band much). Returns (means (n, 3), counts (n,))."""
    counts = np.bincount(keys, minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(keys, colours[:, c], minlength=n) for c in range(3)], axis=1)
    first = sums / np.maximum(counts, 1)[:, None]
    dist = np.abs(colours - first[keys]).sum(axis=1)
    mean_dist = np.bincount(keys, dist, minlength=n) / np.maximum(counts, 1)
    keep = dist <= 1.5 * mean_dist[keys] + 1e-6
    counts = np.bincount(keys[keep], minlength=n).astype(np.float64)
    sums = np.stack([np.bincount(keys[keep], colours[keep, c], minlength=n) for c in range(3)],
                    axis=1)
    return sums / np.maximum(counts, 1)[:, None], counts


def _band_profile(means: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(B, 3) band colours smoothed along the bands (weights by count), empty bands taking
    the nearest band that has samples. ``counts`` (B,) > 0 somewhere."""
    kernel = np.array([1.0, 2.0, 3.0, 2.0, 1.0]) / 9.0
    num = np.stack([np.convolve(means[:, c] * counts, kernel, "same") for c in range(3)], 1)
    den = np.convolve(counts, kernel, "same")
    filled = den > 0
    profile = num / np.maximum(den, 1e-9)[:, None]
    idx = np.flatnonzero(filled)
    nearest = idx[np.abs(np.arange(len(den))[:, None] - idx[None, :]).argmin(axis=1)]
    return profile[nearest]


def along_bands(profile: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Colours (N, 3) at positions ``t`` (N,) in [0, 1] along a region's axis: the band
    profile (B, 3) read linearly between the bands' centres (held beyond the end ones), so
    that the completion has no step where one band meets the next."""
    centres = (np.arange(len(profile)) + 0.5) / len(profile)
    return np.stack([np.interp(t, centres, profile[:, c]) for c in range(3)],
                    axis=1).astype(np.float32)


def _region_axes(points: np.ndarray, region: np.ndarray, names, n_regions: int) -> np.ndarray:
    """Each texel's position along its region's long axis, 0..1 (N,) float32.

    The axis is the region's principal direction pointing away from the torso for the limbs,
    and straight down (-Y) for the torso, hips, neck and head; 0 is the region's near end."""
    t = np.zeros(len(points), np.float32)
    torso = names.index("torso") if "torso" in names else None
    torso_centre = points[region == torso].mean(axis=0) if torso is not None and (
        region == torso).any() else points.mean(axis=0)
    for r in range(n_regions):
        sel = np.flatnonzero(region == r)
        if len(sel) < 3:
            continue
        p = points[sel]
        kind = names[r].split(".")[0]
        if kind in _UNSIDED:
            # Down the body (a bust's torso is wider than it is tall: no principal axis).
            centre, axis = p.mean(axis=0), np.array([0.0, -1.0, 0.0])
        else:
            sub = p[:: max(1, len(p) // 4000)]
            centre = sub.mean(axis=0)
            _, _, vt = np.linalg.svd(sub - centre, full_matrices=False)
            axis = vt[0]
            if np.dot(centre - torso_centre, axis) < 0:
                axis = -axis
        s = (p - centre) @ axis
        lo, hi = float(s.min()), float(s.max())
        t[sel] = (s - lo) / max(hi - lo, 1e-9)
    return t


def completion_colours(points: np.ndarray, region: np.ndarray, names, colours: np.ndarray,
                       weight: np.ndarray, in_frame: np.ndarray | None = None,
                       band_colour: str = TextureConfig.band_colour,
                       band_sides: float = TextureConfig.band_sides,
                       head_skin: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """The completion of every texel from the well-seen ones.

    Args:
        points: (N, 3) texel positions (world metres, +Y up).
        region: (N,) int64 region index into ``names`` (:func:`texture_regions`).
        colours: (N, 3) float32 the photo's colours (read only where ``weight`` > 0).
        weight: (N,) float32 :func:`seen_weight`.
        in_frame: (N,) bool, the texel projects inside the photo (None: all do). An unseen
            region mostly outside the photo (legs below an upper-body frame) takes neutral
            clothing (or the skin tone for hands and neck), not its neighbours' colours.
        band_colour: each band's colour from its well-seen texels,
            :attr:`~avatar.config.TextureConfig.band_colour`.
        band_sides: where the texels this share of a trunk band's half-width or more from
            its middle (in x) show another garment than the whole band, the band takes their
            colour, :attr:`~avatar.config.TextureConfig.band_sides` (0: never).
        head_skin: (N, 3) the skin colour of each head texel where the face is seen
            (:func:`head_skin_field`); None: the face's median skin everywhere.

    Returns:
        (completion (N, 3) float32 sRGB 0..255, regions: name -> {``seen``: the share of its
        texels well seen, ``source``: ``photo``, ``twin <name>``, ``neighbour <name>``,
        ``crown`` or ``crown and face skin`` (the head: :func:`_hair_share`), ``face skin``,
        ``torso's colour (outside the photo)`` (an arm below the frame: a sleeve) or
        ``default``}).
    """
    n_regions = len(names)
    # The trunk's regions share their bands, in height: where the front shows a hem, the
    # back has it at the same height, whichever of the trunk's parts lies there.
    group_of = np.arange(n_regions)
    trunk = [names.index(k) for k in _TRUNK if k in names]
    group_of[trunk] = trunk[0] if trunk else 0
    group = group_of[region]
    t = _region_axes(points, group, names, n_regions)
    band = np.minimum((t * BANDS).astype(np.int64), BANDS - 1)
    good = weight >= 0.5
    keys = group * BANDS + band
    statistic = dominant_colours if band_colour == "mode" else _trimmed_means
    means, counts = statistic(keys[good], colours[good], n_regions * BANDS)
    if trunk and band_sides > 0:
        # Where the sides show another garment than the whole band (not the same one shaded
        # darker at the sides), the sides' colour: the back is what the sides are.
        sub = np.flatnonzero(group == trunk[0])
        use = sub[good[sub] & _sides(points[sub, 0], band[sub], good[sub], band_sides)]
        side, side_counts = statistic(keys[use], colours[use], n_regions * BANDS)
        other = (side_counts > 0) & ~_shaded_alike(side, means, SHADE_RATIO)
        means = np.where(other[:, None], side, means)
        counts = np.where(other, side_counts, counts)
    means, counts = means.reshape(n_regions, BANDS, 3), counts.reshape(n_regions, BANDS)
    size = np.bincount(region, minlength=n_regions)
    seen_share = np.bincount(region[good], minlength=n_regions) / np.maximum(size, 1)
    group_share = (np.bincount(group[good], minlength=n_regions)
                   / np.maximum(np.bincount(group, minlength=n_regions), 1))
    is_seen = ((group_share >= _MIN_SEEN) & (counts.sum(axis=1) > 0))[group_of]
    profiles = {g: _band_profile(means[g], counts[g]) for g in np.flatnonzero(is_seen)
                if group_of[g] == g}
    framed = (np.ones(n_regions) if in_frame is None else
              np.bincount(region[in_frame], minlength=n_regions) / np.maximum(size, 1))

    head = names.index("head") if "head" in names else None
    skin, skin_source = np.array(DEFAULT_COLOURS["skin"], np.float32), "default"
    if head is not None and is_seen[head]:
        seen_skin = face_skin(points, colours, good & (region == head))
        if seen_skin is not None:
            skin, skin_source = seen_skin, "face skin"

    torso = names.index("torso") if "torso" in names else None
    out = np.zeros((len(points), 3), np.float32)
    info = {}
    for r, name in enumerate(names):
        sel = region == r
        if not sel.any():
            continue
        kind, _, side = name.partition(".")
        if kind == "head":
            source, crown = _crown(points, colours, good, sel)
            if skin_source == "face skin":
                hair = _hair_share(points[sel])[:, None]
                skin_here = skin if head_skin is None else head_skin[sel]
                out[sel] = hair * crown + (1.0 - hair) * skin_here
                source = f"{source} and face skin"
            else:
                out[sel] = crown
            info[name] = {"seen": float(seen_share[r]), "source": source}
            continue
        chain = [] if not is_seen[r] and framed[r] < 0.5 else [
            group_of[names.index(c)] for c in _sources(name)
            if c in names and is_seen[names.index(c)]]
        if chain:
            src = chain[0]
            # (a seen region is its own first source; the trunk's regions are one)
            out[sel] = along_bands(profiles[src], t[sel])
            source = ("photo" if src == group_of[r] else
                      f"twin {names[src]}" if names[src].split(".")[0] == kind else
                      f"neighbour {names[src]}")
        elif kind in _SLEEVE_KINDS and torso is not None and is_seen[torso]:
            # An arm outside the photo: a sleeve of the top the photo shows (its overall
            # colour, not the band at the same height).
            out[sel] = np.average(means[torso], axis=0, weights=counts[torso])
            source = "torso's colour (outside the photo)"
        elif kind in _SKIN_KINDS:
            out[sel], source = skin, skin_source
        else:
            out[sel], source = DEFAULT_COLOURS.get(kind, DEFAULT_COLOURS["other"]), "default"
            if framed[r] < 0.5:
                source = "default (outside the photo)"
        info[name] = {"seen": float(seen_share[r]), "source": source}
    return out, info


#: two colours (sRGB levels) are one garment shaded differently when every channel's
#: ``(a + SHADE_OFFSET) / (b + SHADE_OFFSET)`` lies within 1 / SHADE_RATIO .. SHADE_RATIO
SHADE_RATIO = 1.6
SHADE_OFFSET = 10.0
def _shaded_alike(a: np.ndarray, b: np.ndarray, ratio: float) -> np.ndarray:
    """Whether colours ``a`` (N, 3) and ``b`` (N, 3) or (3,) (sRGB levels) differ only as one
    surface shaded differently: (N,) bool, every channel's ``(a + SHADE_OFFSET) / (b +
    SHADE_OFFSET)`` within ``1 / ratio`` .. ``ratio``."""
    r = (a + SHADE_OFFSET) / (b + SHADE_OFFSET)
    return ((r >= 1.0 / ratio) & (r <= ratio)).all(axis=1)


#: fewest well-seen texels on a band's sides for :func:`_sides` to prefer them
_MIN_SIDE_SAMPLES = 50


def _sides(x: np.ndarray, keys: np.ndarray, good: np.ndarray, share: float) -> np.ndarray:
    """Which texels count for their band's colour, (N,) bool: those whose ``x`` (N,) lies
    ``share`` of the band's half-width or more from the middle of the band's extent in x
    (over all its texels; ``keys`` (N,) int64 >= 0, the band), in every band where at least
    :data:`_MIN_SIDE_SAMPLES` such texels are ``good`` (N,) bool; all texels elsewhere. The
    sides of a torso say what its back is; the middle of its front carries what the front
    alone has (a print, a tie, an open jacket's shirt, a neckline)."""
    if not len(keys):
        return np.zeros(0, bool)
    order = np.argsort(keys, kind="stable")
    n = int(keys.max()) + 1
    start = np.concatenate(([0], np.cumsum(np.bincount(keys, minlength=n))[:-1]))
    present = np.bincount(keys, minlength=n) > 0
    lo = np.zeros(n)
    hi = np.zeros(n)
    lo[present] = np.minimum.reduceat(x[order], start[present])
    hi[present] = np.maximum.reduceat(x[order], start[present])
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    side = np.abs(x - mid[keys]) >= share * half[keys]
    enough = np.bincount(keys[good & side], minlength=n) >= _MIN_SIDE_SAMPLES
    return side | ~enough[keys]


def _sources(name: str) -> list[str]:
    """The regions an unseen region takes its colours from, in order: itself (when seen), its
    left/right twin, then its neighbours (same side first)."""
    kind, _, side = name.partition(".")
    out = [name]
    if side:
        out.append(f"{kind}.{'R' if side == 'L' else 'L'}")
    for k in _NEIGHBOURS.get(kind, ()):
        if k in _UNSIDED:
            out.append(k)
        elif side:
            out += [f"{k}.{side}", f"{k}.{'R' if side == 'L' else 'L'}"]
        else:
            out += [f"{k}.L", f"{k}.R"]
    return out


def _hair_share(p: np.ndarray) -> np.ndarray:
    """How much of the crown's colour each head texel takes (the rest: the face's skin):
    (N,) in [0, 1] from the texels' positions (N, 3): full above 80% of the head's height
    and behind its centre (seen from the camera), none on the lower front (cheeks, jaw), so
    the side of a face seen from the front stays skin and the back of the head is hair."""
    y = p[:, 1]
    height = (y - y.min()) / max(float(np.ptp(y)), 1e-9)
    z = p[:, 2]
    behind = (z.mean() - z) / max(0.5 * float(np.ptp(z)), 1e-9)
    return np.maximum(_smoothstep(height, 0.55, 0.8), _smoothstep(behind, -0.1, 0.4))


def dominant_colour(colours: np.ndarray, radius: float = 40.0, rounds: int = 5) -> np.ndarray:
    """The colour most of ``colours`` (N, 3) sRGB 0..255 share, (3,) float32 (N > 0): the
    mode of :func:`dominant_colours` with a single key (where the mean of a navy cap with a
    gold badge and a white highlight is a grey no part of it has)."""
    c = np.asarray(colours, np.float32)
    return dominant_colours(np.zeros(len(c), np.int64), c, 1, radius, rounds)[0][0]


def dominant_colours(keys: np.ndarray, colours: np.ndarray, n: int, radius: float = 40.0,
                     rounds: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Per key, the colour most of its samples share.

    Args:
        keys: (N,) int64 in [0, n).
        colours: (N, 3) sRGB 0..255.
        n: the number of keys.
        radius: the mean shift's radius (sRGB levels).
        rounds: mean-shift rounds.

    Returns:
        (modes (n, 3) float32, counts (n,) float64): each key's mode starts at the mean of its
        samples in the fullest cell of a 32-level colour histogram and moves ``rounds`` times
        to the mean of its samples within ``radius`` of it; counts are those samples (a key
        without samples: mode 0, count 0).
    """
    keys = np.asarray(keys, np.int64)
    c = np.asarray(colours, np.float32)
    cell = np.clip(c // 32, 0, 7).astype(np.int64)
    cell = (cell[:, 0] * 8 + cell[:, 1]) * 8 + cell[:, 2]
    hist = np.bincount(keys * 512 + cell, minlength=n * 512).reshape(n, 512)
    full = cell == hist.argmax(axis=1)[keys]

    def means(sel):
        cnt = np.bincount(keys[sel], minlength=n).astype(np.float64)
        sums = np.stack([np.bincount(keys[sel], c[sel, k], minlength=n) for k in range(3)], 1)
        return sums / np.maximum(cnt, 1)[:, None], cnt

    centre, count = means(full)
    for _ in range(rounds):
        near = np.linalg.norm(c - centre[keys], axis=1) <= radius
        moved, cnt = means(near)
        centre = np.where(cnt[:, None] > 0, moved, centre)
        count = np.where(cnt > 0, cnt, count)
    return centre.astype(np.float32), count


def _crown(points, colours, good, sel) -> tuple[str, np.ndarray]:
    """The head's completion: the dominant colour (:func:`dominant_colour`) of the top 30%
    of its well-seen texels (hair, a cap or the scalp), else a neutral hair colour. Returns
    (source, (3,) colour)."""
    seen = good & sel
    if not seen.any():
        return "default", np.array(DEFAULT_COLOURS["head"], np.float32)
    y = points[:, 1]
    top = y[sel].max() - 0.3 * np.ptp(y[sel])
    crown = seen & (y >= top)
    if not crown.any():
        return "default", np.array(DEFAULT_COLOURS["head"], np.float32)
    return "crown", dominant_colour(colours[crown])


def bake_texture(rgb: np.ndarray, mask: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                 uv: np.ndarray, face_uv: np.ndarray, face_part: np.ndarray, camera,
                 part_labels=None, config: TextureConfig = TextureConfig(),
                 parts: bool = False, base_face_uv: np.ndarray | None = None) -> Texture:
    """Bake the photo into a UV texture.

    Args:
        rgb: (H, W, 3) uint8 photo.
        mask: (H, W) bool person silhouette.
        vertices: (V, 3) world metres (posed, as the camera saw them).
        faces: (F, 3) int64.
        uv: (T, 2) float texture coordinates with v up (OpenGL, as Anny ships them).
        face_uv: (F, 3) int64 into ``uv``.
        face_part: (F,) int body-part label per face (for region statistics).
        camera: the fit's orthographic camera (``project``, ``scale``, ``width``, ``height``).
        part_labels: the label of each part (the body model's bone labels), grouping parts
            into :func:`texture_regions`; None: every part its own region, no head rule.
        config: :class:`~avatar.config.TextureConfig`.
        parts: also return the bake's layers (:attr:`Texture.layers`, ``completed`` only).
        base_face_uv: (F0, 3) int, the face UVs of a mesh with the same ``uv`` of which most
            of these faces are faces (the body model's): the layout is then that mesh's,
            stored once (:func:`subset_layout`), instead of rasterised for this mesh alone.

    Returns:
        :class:`Texture`.
    """
    start = time.perf_counter()
    size = config.size
    h, w = mask.shape
    layout = _cached_layout(uv, face_uv, size, base_face_uv)
    texel, face, bary = layout.texel, layout.face, layout.bary
    corner = faces[face]  # (N, 3): per texel, not per face (a third of the bake's time)
    points = at_texels(vertices, corner, bary)
    if config.smooth_normals and config.back_fill == "completed":
        # The vertex normals' z read linearly across each face (not renormalised: across one
        # face of a smooth surface the normals differ by a few degrees).
        normal_z = at_texels(vertex_normals(vertices, faces)[:, 2:3], corner, bary)[:, 0]
    else:
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal_z = (cross[:, 2] / (np.linalg.norm(cross, axis=1) + 1e-12))[face]

    proj = camera.project(points)
    vproj = camera.project(vertices)
    depth = depth_buffer(vproj, vertices[:, 2].astype(np.float64), faces, w, h)
    ui = np.clip(proj[:, 0].astype(np.int64), 0, w - 1)
    vi = np.clip(proj[:, 1].astype(np.int64), 0, h - 1)
    in_frame = (proj[:, 0] >= 0) & (proj[:, 0] < w) & (proj[:, 1] >= 0) & (proj[:, 1] < h)
    on_person = in_frame & mask[vi, ui]
    gap = depth[vi, ui] - points[:, 2]  # metres behind the nearest surface at the pixel
    visible = on_person & (gap <= VISIBLE_GAP_M[0])

    colours = np.zeros((len(texel), 3), np.float32)
    colours[on_person] = _sample(rgb, proj[on_person, 0], proj[on_person, 1])
    labels = part_labels if part_labels is not None else [str(i) for i in range(
        int(face_part.max()) + 1)]
    if config.back_fill == "completed":
        region_of_part, names = texture_regions(labels)
        edge = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
        rows = np.flatnonzero(mask.any(axis=1))
        person_px = float(rows[-1] - rows[0] + 1) if len(rows) else float(h)
        vis = visibility(on_person, gap)
        region = region_of_part[face_part[face]]
        facing = np.array(config.facing, np.float32)[None, :].repeat(len(texel), axis=0)
        if "head" in names:
            facing[region == names.index("head")] = config.head_facing
        weight = seen_weight(vis, normal_z, edge[vi, ui],
                             max(1.0, config.edge_fraction * person_px),
                             (facing[:, 0], facing[:, 1]))
        head_skin = None
        if config.head_skin == "harmonic" and "head" in names:
            head_skin = head_skin_field(
                points, colours, weight, np.isin(region, [names.index(k) for k in ("head", "neck")
                                                  if k in names]),
                faces, corner, bary, len(vertices))
        fill, regions = completion_colours(points, region, names, colours, weight, in_frame,
                                           config.band_colour, config.band_sides, head_skin)
        if config.fill_smooth > 0:
            fill = smoothed_on_surface(fill, faces, corner, bary, len(vertices),
                                       config.fill_smooth)
        if config.back_projection > 0 and on_person.any():
            # Behind the body, the garment's layout as the front shows it, blurred well past
            # any print or face (a top over trousers, a patterned skirt), mixed into the bands.
            behind = _blurred_at(rgb, mask, config.back_blur * person_px, proj, on_person)
            mix = np.where(on_person, config.back_projection, 0.0).astype(np.float32)
            if "head" in names:
                mix[region == names.index("head")] = 0.0  # the head's back: the crown's rule
            fill = mix[:, None] * behind + (1.0 - mix[:, None]) * fill
        if config.local_blur > 0 and on_person.any():
            # What the photo shows at a grazing angle or by the silhouette's edge: its colour
            # averaged over the person's pixels round the texel's (no background, no
            # one-pixel streak), where the texel is visible; the region's completion behind.
            near = _blurred_at(rgb, mask, config.local_blur * person_px, proj, on_person)
            local = vis
            if config.local_reach is not None:
                local = vis * _smoothstep(normal_z, facing[:, 0] - config.local_reach,
                                          facing[:, 0])
            fill = local[:, None] * near + (1.0 - local[:, None]) * fill
        if parts:
            layers = {"photo": colours, "weight": weight[:, None], "fill": fill,
                      "covered": np.ones((len(texel), 1), np.float32), "points": points}
        colours = weight[:, None] * colours + (1.0 - weight[:, None]) * fill
        seen_fraction = float((weight >= 0.5).mean())
    else:
        seen = visible & (normal_z > 0.15)
        head_part = list(labels).index("head") if "head" in list(labels) else None
        colours = _earlier_fill(colours, seen, on_person, points, face_part[face], face_part,
                                head_part, config.back_fill)
        seen_fraction, regions = float(seen.mean()), {}

    image = np.zeros((size * size, 3), np.float32)
    image[texel] = colours
    image = np.clip(image[layout.gutter_source], 0, 255).astype(np.uint8).reshape(size, size, 3)
    gl_uv = np.stack((uv[:, 0], 1.0 - uv[:, 1]), axis=1).astype(np.float32)
    if parts and config.back_fill == "completed":
        for name, values in layers.items():
            grid = np.zeros((size * size, values.shape[1]), np.float32)
            grid[texel] = values
            layers[name] = grid.reshape(size, size, -1)
    else:
        layers = None
    return Texture(image=image, uv=gl_uv, face_uv=face_uv, seen_fraction=seen_fraction,
                   regions=regions, seconds=time.perf_counter() - start, layers=layers)


def face_skin(points: np.ndarray, colours: np.ndarray, seen: np.ndarray) -> np.ndarray | None:
    """The face's skin colour, (3,) float: the median colour of the lower two thirds (below
    the hairline) of the head's well-seen texels ``seen`` (N,) bool, at ``points`` (N, 3) with
    ``colours`` (N, 3); None when none is seen."""
    y = points[seen, 1]
    if not len(y):
        return None
    face = seen.copy()
    face[seen] = y <= y.min() + 0.66 * np.ptp(y)
    return np.median(colours[face], axis=0) if face.any() else None


#: a seen head texel seeds the harmonic skin when each channel of its colour is within this
#: factor of the face's skin colour (+10 levels): shaded skin does, hair, brows, glasses do not
SKIN_RATIO = 2.0
#: ... and when the photo shows it at least this well (:func:`seen_weight`)
SKIN_SEED_WEIGHT = 0.99


def head_skin_field(points: np.ndarray, colours: np.ndarray, weight: np.ndarray,
                    head: np.ndarray, faces: np.ndarray, corner: np.ndarray, bary: np.ndarray,
                    n_vertices: int) -> np.ndarray | None:
    """The skin the photo shows well on the head, carried harmonically over the rest of the
    head (and the neck): (N, 3) float32 per texel, or None where the face is not seen. The
    side of a face seen from the front continues the cheek's colour where the photo stops
    showing it, instead of stepping to one skin colour there; texels of another colour than
    the face's skin (:data:`SKIN_RATIO`: hair, brows, glasses) do not seed it.

    Args:
        points: (N, 3) texel positions; colours: (N, 3) the photo's colour per texel;
        weight: (N,) :func:`seen_weight`; head: (N,) bool the texels of the head and the neck.
        faces: (F, 3) the surface's triangles; corner: (N, 3) ``faces[face]`` per texel;
        bary: (N, 3); n_vertices: the surface's vertex count.
    """
    at = np.flatnonzero(head)
    if not len(at):
        return None
    colours, corner, bary = colours[at], corner[at], bary[at]
    good = weight[at] >= SKIN_SEED_WEIGHT
    skin = face_skin(points[at], colours, good)
    if skin is None:
        return None
    good &= _shaded_alike(colours, np.asarray(skin, np.float32), SKIN_RATIO)
    if not good.any():
        return None
    values, count = _at_nearest_vertices(colours, corner, bary, n_vertices, good)
    inside = np.bincount(corner.ravel(), minlength=n_vertices) > 0
    free = inside & (count == 0)
    if free.any():
        keep = np.flatnonzero(inside)
        index = np.full(n_vertices, -1, np.int64)
        index[keep] = np.arange(len(keep))
        sub = index[faces[inside[faces].all(axis=1)]]
        values[keep] = harmonic_fill(sub, values[keep], free[keep])
    out = np.zeros((len(head), 3), np.float32)
    out[at] = at_texels(values.astype(np.float32), corner, bary.astype(np.float32))
    return out


def _at_nearest_vertices(values: np.ndarray, corner: np.ndarray, bary: np.ndarray,
                         n_vertices: int, select: np.ndarray | None = None):
    """Texel values (N, C) carried to the surface's vertices: each vertex the mean of the
    texels (those of ``select`` (N,) bool, None: all) whose nearest triangle corner it is.
    Returns (means (V, C) float64, 0 where no texel is nearest; counts (V,) float64)."""
    nearest = corner[np.arange(len(corner)), np.argmax(bary, axis=1)]
    if select is not None:
        nearest, values = nearest[select], values[select]
    count = np.bincount(nearest, minlength=n_vertices).astype(np.float64)
    means = np.stack([np.bincount(nearest, values[:, c], minlength=n_vertices)
                      for c in range(values.shape[1])], axis=1) / np.maximum(count, 1)[:, None]
    return means, count


def smoothed_on_surface(values: np.ndarray, faces: np.ndarray, corner: np.ndarray,
                        bary: np.ndarray, n_vertices: int, rounds: int) -> np.ndarray:
    """Texel values smoothed over the surface: carried to its vertices, averaged with their
    neighbours ``rounds`` times, and read back at the texels.

    Args:
        values: (N, C) float per texel. faces: (F, 3) int the surface's triangles.
        corner: (N, 3) int the vertices of each texel's triangle (``faces[face]``); bary:
            (N, 3) its barycentric coordinates there.
        n_vertices: the surface's vertex count. rounds: neighbour averages (each takes half
            of a vertex's value from the mean of its neighbours).

    Returns:
        (N, C) float32: a function linear on each triangle, so no step where the texels of
        one triangle meet another's. A vertex takes the mean of the texels nearest to it
        among its triangles' corners; one that no texel is nearest to, its neighbours'.
    """
    v, count = _at_nearest_vertices(values, corner, bary, n_vertices)
    known = count > 0
    average = neighbour_average(faces, n_vertices)
    for _ in range(rounds):
        weight = known.astype(np.float64)
        share = average @ weight  # the mean over the neighbours that have a value
        mean = (average @ (v * weight[:, None])) / np.maximum(share, 1e-12)[:, None]
        has = share > 0
        v = np.where((known & has)[:, None], 0.5 * v + 0.5 * mean,
                     np.where(has[:, None], mean, v))
        known = known | has
    return at_texels(v.astype(np.float32), corner, bary.astype(np.float32))


def at_texels(values: np.ndarray, corner: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Per-vertex ``values`` (V, C) read at texels: (N, C), the barycentric blend ``bary``
    (N, 3) of each texel's triangle corners ``corner`` (N, 3), as three vertex gathers."""
    out = values[corner[:, 0]] * bary[:, :1]
    for j in (1, 2):
        out += values[corner[:, j]] * bary[:, j:j + 1]
    return out


def _masked_blur(rgb: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """The photo's colours averaged with a Gaussian of ``sigma_px`` over the person's pixels
    only (normalised convolution): (H, W, 3) uint8, the background never bleeding in."""
    m = mask.astype(np.float32)
    sigma = max(float(sigma_px), 0.5)
    num = cv2.GaussianBlur(rgb.astype(np.float32) * m[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(m, (0, 0), sigma)
    out = num / np.maximum(den, 1e-6)[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def _blurred_at(rgb, mask, sigma_px: float, proj: np.ndarray, on_person: np.ndarray):
    """:func:`_masked_blur` sampled at the texels' projections ``proj`` (N, 2) where they fall
    on the person (``on_person`` (N,)); 0 elsewhere. Returns (N, 3) float32."""
    out = np.zeros((len(proj), 3), np.float32)
    out[on_person] = _sample(_masked_blur(rgb, mask, sigma_px), proj[on_person, 0],
                             proj[on_person, 1])
    return out


def _earlier_fill(colours, seen, on_person, points, parts, face_part, head_part, back_fill):
    """The earlier rules for unseen texels (``projected``: the photo colour through the body
    where the projection falls on the person, else the part's mean; ``mean``: the part's
    mean); the back of the head takes the crown's mean colour."""
    global_mean = colours[seen].mean(axis=0) if seen.any() else np.full(3, 128.0, np.float32)
    n_parts = int(face_part.max()) + 1
    sums = np.zeros((n_parts, 3))
    np.add.at(sums, parts[seen], colours[seen])
    counts = np.bincount(parts[seen], minlength=n_parts)[:, None]
    part_mean = np.where(counts > 0, sums / np.maximum(counts, 1), global_mean)
    unseen = ~seen
    use_projection = unseen & on_person
    if back_fill == "mean":
        use_projection[:] = False
    colours[unseen & ~use_projection] = part_mean[parts][unseen & ~use_projection]
    if head_part is not None:
        head = parts == head_part
        if (head & seen).any():
            source, crown_colour = _crown(points, colours, seen, head)
            colours[head & unseen] = part_mean[head_part] if source == "default" else crown_colour
    return colours


def textured_mesh(rgb: np.ndarray, mask: np.ndarray, surface: Surface, skeleton: Skeleton,
                  camera, config: TextureConfig = TextureConfig(),
                  base_face_uv: np.ndarray | None = None) -> tuple[AvatarMesh, Texture]:
    """The texture stage: the photo baked into the surface's UV layout (:func:`bake_texture`,
    ``base_face_uv`` as there), and the avatar mesh as exported (UVs in glTF's convention, v
    down).

    Returns:
        (:class:`~avatar.records.AvatarMesh`, :class:`Texture`).
    """
    texture = bake_texture(rgb, mask, surface.vertices, surface.faces, surface.uv,
                           surface.face_uv, surface.face_part, camera,
                           part_labels=skeleton.names, config=config,
                           base_face_uv=base_face_uv)
    mesh = AvatarMesh(vertices=surface.vertices, faces=surface.faces, uv=texture.uv,
                      face_uv=texture.face_uv, texture=texture.image, skeleton=skeleton,
                      joints=surface.joints, weights=surface.weights,
                      morph_names=surface.morph_names, morph_deltas=surface.morph_deltas)
    return mesh, texture
