"""Tests of the texture stage (avatar.stages.texture) and the colour evaluation
(avatar.eval.colour): what the photo shows is kept, the back is never the front seen through
the body, unseen regions take their twin's, their neighbour's or neutral colours, renders
return stored colours, and the colour measure's analytic cases."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import trimesh

from avatar.config import TextureConfig
from avatar.errors import ConfigError
from avatar.geometry.camera import Camera
from avatar.stages.texture import (DEFAULT_COLOURS, bake_texture, completion_colours,
                                   seen_weight, texture_regions)

GREEN, RED = np.array([40, 170, 60]), np.array([230, 30, 30])


def _atlas_sphere(subdivisions=3, radius=0.5):
    """An icosphere with a per-face UV atlas (every face its own cell): (V, F, uv, face_uv)."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    v = np.asarray(s.vertices, np.float64) + [0.0, 1.0, 0.0]
    f = np.asarray(s.faces, np.int64)
    n = int(np.ceil(np.sqrt(len(f))))
    cell = 1.0 / n
    k = np.arange(len(f))
    origin = np.stack(((k % n) * cell, (k // n) * cell), axis=1)
    corners = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]) * cell
    uv = (origin[:, None, :] + corners[None]).reshape(-1, 2)
    return v, f, uv.astype(np.float32), np.arange(3 * len(f)).reshape(-1, 3)


def _photo(camera: Camera, v, logo: bool = True):
    """A green person (the sphere's silhouette) with a red disc in the middle of the front."""
    h, w = camera.height, camera.width
    yy, xx = np.mgrid[0:h, 0:w]
    cu, cv_ = camera.project(np.array([[0.0, 1.0, 0.0]]))[0]
    r = 0.5 * camera.scale
    mask = (xx + 0.5 - cu) ** 2 + (yy + 0.5 - cv_) ** 2 < r ** 2
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[mask] = GREEN
    if logo:
        rgb[(xx + 0.5 - cu) ** 2 + (yy + 0.5 - cv_) ** 2 < (0.35 * r) ** 2] = RED
    return rgb, mask


def _texel_colours(texture, v, f, uv, face_uv):
    """Each face's texture colour at its UV centroid and the face's centroid (F, 3) x 2."""
    size = texture.image.shape[0]
    centre_uv = texture.uv[face_uv].mean(axis=1)  # glTF convention: v down
    px = np.clip((centre_uv * size).astype(int), 0, size - 1)
    return texture.image[px[:, 1], px[:, 0]].astype(int), v[f].mean(axis=1)


@pytest.fixture(scope="module")
def sphere_scene():
    v, f, uv, face_uv = _atlas_sphere()
    cam = Camera(scale=200.0, cx=160.0, cy=300.0, width=320, height=320)
    rgb, mask = _photo(cam, v)
    return v, f, uv, face_uv, cam, rgb, mask


def test_back_is_not_the_front_seen_through_the_body(sphere_scene):
    """The red logo on the front stays on the front; with ``completed`` the back takes the
    region's own garment colour (green), where the earlier ``projected`` fill copies the
    logo through the body onto the back."""
    v, f, uv, face_uv, cam, rgb, mask = sphere_scene
    part = np.zeros(len(f), np.int64)
    labels = ("spine01",)
    res = {}
    for fill in ("completed", "projected"):
        tex = bake_texture(rgb, mask, v, f, uv, face_uv, part, cam, part_labels=labels,
                           config=TextureConfig(size=512, back_fill=fill))
        res[fill] = _texel_colours(tex, v, f, uv, face_uv)
    colour, centre = res["completed"]
    front_middle = (centre[:, 2] > 0.45) & (np.hypot(centre[:, 0], centre[:, 1] - 1.0) < 0.08)
    back = centre[:, 2] < -0.3
    assert np.abs(colour[front_middle] - RED).max() < 40  # the logo kept where seen
    assert np.abs(colour[back] - GREEN).max() < 40  # the back: the garment, no logo
    old, _ = res["projected"]
    assert (np.abs(old[back] - RED).sum(axis=1) < 60).any()  # the earlier rule mirrored it


def test_bake_is_deterministic(sphere_scene):
    v, f, uv, face_uv, cam, rgb, mask = sphere_scene
    part = np.zeros(len(f), np.int64)
    a = bake_texture(rgb, mask, v, f, uv, face_uv, part, cam, part_labels=("spine01",),
                     config=TextureConfig(size=256))
    b = bake_texture(rgb, mask, v, f, uv, face_uv, part, cam, part_labels=("spine01",),
                     config=TextureConfig(size=256))
    assert a.image.tobytes() == b.image.tobytes()
    assert a.regions == b.regions == {"torso": {"seen": a.regions["torso"]["seen"],
                                                "source": "photo"}}


def test_texture_regions_group_the_body_models_bones():
    labels = ("pelvis.L", "upperleg01.L", "lowerleg02.R", "toe1-1.R", "spine03", "clavicle.L",
              "upperarm02.R", "lowerarm01.L", "finger3-2.L", "metacarpal1.R", "wrist.R",
              "neck01", "head", "jaw")
    region, names = texture_regions(labels)
    got = [names[r] for r in region]
    assert got == ["hips", "upperleg.L", "lowerleg.R", "foot.R", "torso", "torso", "upperarm.R",
                   "lowerarm.L", "hand.L", "hand.R", "hand.R", "neck", "head", "other"]


def test_seen_weight_cases():
    vis = np.array([False, True, True, True, True, True])
    nz = np.array([1.0, 1.0, 0.1, 0.35, 1.0, 1.0])
    edge = np.array([50.0, 50.0, 50.0, 50.0, 0.5, 5.0])
    w = seen_weight(vis, nz, edge, 10.0, facing=(0.2, 0.5))
    assert w[0] == 0.0 and w[1] == 1.0  # hidden; facing the camera, well inside
    assert w[2] == 0.0  # grazing: below facing[0]
    assert 0.0 < w[3] < 1.0 and w[3] == pytest.approx(0.5)  # half way up the ramp
    assert w[4] == 0.0 and 0.0 < w[5] < 1.0  # at the silhouette's edge, then rising
    assert np.all(np.diff(seen_weight(np.ones(50, bool), np.linspace(-1, 1, 50),
                                      np.full(50, 99.0), 10.0)) >= 0)


def _limb(n, y0, y1, x, z_front=True):
    y = np.linspace(y0, y1, n)
    z = np.where(np.arange(n) % 2 == 0, 0.05, -0.05)  # alternate front and back texels
    return np.stack((np.full(n, x), y, z), axis=1)


def test_completion_bands_twins_neighbours_and_defaults():
    """A seen arm whose sleeve (blue) ends half way to a bare forearm (skin): its back takes
    blue above, skin below; the other arm, hidden, takes its twin's bands; a thigh outside
    the photo takes neutral trousers; a hidden hand takes the face's skin."""
    blue, skin = np.array([30, 40, 200.0]), np.array([200, 150, 120.0])
    names = ("torso", "upperarm.L", "upperarm.R", "upperleg.L", "hand.R", "head")
    parts = []
    parts.append(_limb(400, 1.2, 1.5, 0.0))        # torso
    parts.append(_limb(400, 1.45, 0.95, 0.3))      # left arm, shoulder -> hand
    parts.append(_limb(400, 1.45, 0.95, -0.3))     # right arm, hidden
    parts.append(_limb(400, 0.9, 0.5, 0.1))        # left thigh, outside the photo
    parts.append(_limb(100, 0.9, 0.85, -0.3))      # right hand, hidden
    parts.append(_limb(400, 1.55, 1.8, 0.0))       # head
    points = np.concatenate(parts)
    region = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    colours = np.zeros((len(points), 3), np.float32)
    weight = np.zeros(len(points), np.float32)
    front = points[:, 2] > 0
    colours[region == 0] = (120, 120, 120)
    arm = region == 1
    colours[arm] = np.where((points[arm, 1] > 1.2)[:, None], blue, skin)
    colours[region == 5] = skin
    for r in (0, 1, 5):
        weight[(region == r) & front] = 1.0
    in_frame = region != 3
    out, info = completion_colours(points, region, names, colours, weight, in_frame)
    back_arm = arm & ~front
    top = back_arm & (points[:, 1] > 1.38)
    low = back_arm & (points[:, 1] < 1.02)
    assert np.abs(out[top] - blue).max() < 5 and np.abs(out[low] - skin).max() < 5
    twin = region == 2
    assert info["upperarm.R"]["source"] == "twin upperarm.L"
    assert np.abs(out[twin & (points[:, 1] > 1.38)] - blue).max() < 5
    assert info["upperleg.L"]["source"] == "default (outside the photo)"
    assert np.abs(out[region == 3] - DEFAULT_COLOURS["upperleg"]).max() < 1e-3
    assert info["hand.R"]["source"] == "face skin"
    assert np.abs(out[region == 4] - skin).max() < 1
    assert info["upperarm.L"]["source"] == "photo" and info["head"]["source"] == "crown and face skin"


def test_the_completion_has_no_step_between_bands():
    """A torso seen in front, its colour a ramp from top to bottom with a step half way: its
    back follows the ramp band by band, with no jump larger than one band's change where two
    bands meet (the completion reads the bands linearly between their centres)."""
    from avatar.stages.texture import BANDS, along_bands

    torso = _limb(4000, 1.5, 0.9, 0.0)
    region = np.zeros(len(torso), np.int64)
    t = (1.5 - torso[:, 1]) / 0.6
    colours = np.stack([40 + 160 * t + 20 * (t > 0.5)] * 3, axis=1).astype(np.float32)
    weight = (torso[:, 2] > 0).astype(np.float32)
    out, _ = completion_colours(torso, region, ("torso",), colours, weight)
    back = np.flatnonzero(torso[:, 2] < 0)
    order = back[np.argsort(torso[back, 1])]
    steps = np.abs(np.diff(out[order, 0]))
    assert steps.max() < 180.0 / BANDS / 4  # piecewise constant bands jump by ~1/12 of it
    assert out[order, 0].min() < 70 and out[order, 0].max() > 190
    profile = np.array([[0, 0, 0], [90, 90, 90], [30, 60, 90]], np.float32)
    np.testing.assert_allclose(along_bands(profile, np.array([1 / 6, 0.5, 5 / 6])), profile,
                               atol=1e-4)
    np.testing.assert_allclose(along_bands(profile, np.array([0.0, 1 / 3, 1.0])),
                               [[0, 0, 0], [45, 45, 45], [30, 60, 90]], atol=1e-4)


def test_texture_config_rejects_unknown_fill_and_bad_ramps():
    with pytest.raises(ConfigError, match="unknown texture back_fill 'mirror': choose one of "
                       "completed, projected, mean"):
        TextureConfig(back_fill="mirror")
    with pytest.raises(ConfigError, match="texture facing"):
        TextureConfig(facing=(0.5, 0.5))
    with pytest.raises(ConfigError, match="edge_fraction"):
        dataclasses.replace(TextureConfig(), edge_fraction=0.0)
    with pytest.raises(ConfigError, match="back_projection"):
        TextureConfig(back_projection=1.5)
    with pytest.raises(ConfigError, match=r"texture fill_smooth -1: give a number of rounds >= 0"):
        TextureConfig(fill_smooth=-1)


# --------------------------------------------------------------------------------------------
# renders and the colour measure
# --------------------------------------------------------------------------------------------

def test_flat_textured_render_returns_the_stored_colour(sphere_scene):
    """An unlit render of a one-colour texture gives that colour (pyrender's default
    material would scale it by 0.4; re-encoding a flat render would brighten it)."""
    from avatar.render import get_renderer, look_from

    v, f, _, _, _, _, _ = sphere_scene
    uv = np.full((len(v), 2), 0.5, np.float32)
    texture = np.zeros((8, 8, 3), np.uint8)
    texture[:] = (200, 120, 40)
    rgb, mask, _ = get_renderer().render(v, f, uv=uv, texture=texture, size=(64, 64),
                                         view=look_from(np.array([0, 1.0, 0]), 0), xmag=0.6,
                                         ymag=0.6, flat=True, encode=False)
    import cv2

    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert inner.sum() > 1000  # (the outline's pixels are antialiased against the background)
    assert np.abs(rgb[inner].astype(int) - (200, 120, 40)).max() <= 1


def test_compare_view_analytic_cases():
    from avatar.eval.colour import compare_view

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    mask = np.zeros((64, 64), bool)
    mask[10:50, 20:40] = True
    same = compare_view(img, mask, img, mask)
    assert same["l1"] == 0.0 and same["ssim"] == pytest.approx(1.0) and same["iou"] == 1.0
    other = img.copy()
    other[mask] = 255 - img[mask]
    flipped = compare_view(other, mask, img, mask)
    assert flipped["l1"] == pytest.approx(np.abs(other[mask].astype(float) - img[mask]).mean()
                                          / 255.0)
    apart = np.zeros_like(mask)
    apart[55:60, 0:5] = True
    disjoint = compare_view(img, apart, img, mask)
    assert disjoint["l1"] is None and disjoint["iou"] == 0.0 and disjoint["pixels"] == 0


def test_arms_outside_the_photo_take_the_tops_colour_and_legs_trousers():
    """An upper-body frame: the arms below it are sleeves of the top it shows, the legs
    neutral trousers, the feet shoes; none of them skin."""
    names = ("torso", "upperarm.L", "upperarm.R", "lowerleg.R", "foot.R")
    parts = [_limb(400, 1.2, 1.5, 0.0), _limb(300, 1.45, 0.95, 0.3),
             _limb(300, 1.45, 0.95, -0.3), _limb(300, 0.5, 0.1, -0.1),
             _limb(100, 0.1, 0.0, -0.1)]
    points = np.concatenate(parts)
    region = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    colours = np.zeros((len(points), 3), np.float32)
    colours[region == 0] = (20, 30, 90)
    weight = ((region == 0) & (points[:, 2] > 0)).astype(np.float32)
    out, info = completion_colours(points, region, names, colours, weight, region == 0)
    for arm in (1, 2):
        assert info[names[arm]]["source"] == "torso's colour (outside the photo)"
        assert np.abs(out[region == arm] - (20, 30, 90)).max() < 1
    assert np.abs(out[region == 3] - DEFAULT_COLOURS["lowerleg"]).max() < 1e-3
    assert np.abs(out[region == 4] - DEFAULT_COLOURS["foot"]).max() < 1e-3


def test_bake_layers_recompose_the_texture(sphere_scene):
    """``parts=True``: the texture is the photo by its weight over the completion, texel by
    texel, and the layers are laid out as the image."""
    v, f, uv, face_uv, cam, rgb, mask = sphere_scene
    part = np.zeros(len(f), np.int64)
    tex = bake_texture(rgb, mask, v, f, uv, face_uv, part, cam, part_labels=("spine01",),
                       config=TextureConfig(size=256), parts=True)
    layers = tex.layers
    covered = layers["covered"][..., 0] > 0
    w = layers["weight"]
    recomposed = w * layers["photo"] + (1 - w) * layers["fill"]
    diff = np.abs(np.clip(recomposed, 0, 255) - tex.image.astype(np.float32))[covered]
    assert covered.mean() > 0.2 and diff.max() <= 1.0
    assert bake_texture(rgb, mask, v, f, uv, face_uv, part, cam, part_labels=("spine01",),
                        config=TextureConfig(size=256)).layers is None


def _strip(n=8):
    """A strip of 2n triangles: vertices (2(n+1), 3), faces (2n, 3)."""
    x = np.arange(n + 1, dtype=np.float64)
    v = np.concatenate((np.stack((x, np.zeros_like(x), np.zeros_like(x)), 1),
                        np.stack((x, np.ones_like(x), np.zeros_like(x)), 1)))
    f = []
    for i in range(n):
        a, b, c, d = i, i + 1, n + 1 + i, n + 2 + i
        f += [(a, b, d), (a, d, c)]
    return v, np.array(f, np.int64)


def test_smoothing_on_the_surface_is_continuous_keeps_constants_and_bounds():
    from avatar.stages.texture import smoothed_on_surface

    v, f = _strip()
    rng = np.random.default_rng(0)
    face = np.repeat(np.arange(len(f)), 20)
    bary = rng.dirichlet(np.ones(3), len(face))
    values = np.where((face < len(f) // 2)[:, None], [[200.0, 0, 0]], [[0.0, 0, 200]])
    # A constant stays itself, whatever the rounds.
    same = smoothed_on_surface(np.full((len(face), 3), 77.0), f, f[face], bary, len(v), 3)
    np.testing.assert_allclose(same, 77.0, atol=1e-4)
    for rounds in (0, 1, 3):
        out = smoothed_on_surface(values, f, f[face], bary, len(v), rounds)
        assert out.min() >= -1e-4 and out.max() <= 200 + 1e-4  # an average of the inputs
        # Where two triangles meet, both give the same value: no step along the edge. Two
        # probe texels at the middle of the edge a red triangle (6: vertices 3, 4, 13) shares
        # with a blue one (9: vertices 4, 14, 13).
        probes = smoothed_on_surface(np.r_[values, [[200.0, 0, 0], [0, 0, 200.0]]], f,
                                     f[np.r_[face, 6, 9]],
                                     np.r_[bary, [[0.0, 0.5, 0.5], [0.5, 0.0, 0.5]]], len(v),
                                     rounds)[-2:]
        assert 10 < probes[0, 0] < 190  # a blend of red and blue there
        np.testing.assert_allclose(probes[0], probes[1], atol=1e-3)
    # More rounds spread the change over more of the strip.
    far = (v[f[face]] * bary[:, :, None]).sum(axis=1)[:, 0] < 1.5  # x: the red end

    few = smoothed_on_surface(values, f, f[face], bary, len(v), 0)[far, 2].max()
    many = smoothed_on_surface(values, f, f[face], bary, len(v), 3)[far, 2].max()
    assert few < 1e-6 < many
    # A vertex no texel reaches takes its neighbours' value.
    lone = smoothed_on_surface(np.full((1, 3), 50.0), f, f[[0]],
                               np.array([[1.0, 0, 0]]), len(v), 1)
    assert np.isfinite(lone).all()


def test_local_colour_stops_short_of_grazing_surface(sphere_scene):
    """Texels seen at a grazing angle take the completion, not the blurred photo at the
    silhouette's edge, beyond ``local_reach`` below the facing ramp (the streaks across the
    side of a face); with ``local_reach=None`` the edge's colour runs onto them."""
    v, f, uv, face_uv, cam, _, _ = sphere_scene
    rgb, mask = _photo(cam, v, logo=False)
    edge = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    rgb[mask & (edge < 6)] = RED  # a red rim round the silhouette
    part = np.zeros(len(f), np.int64)
    fills = {}
    for reach in (0.1, None):
        config = TextureConfig(size=256, facing=(0.4, 0.6), local_reach=reach)
        tex = bake_texture(rgb, mask, v, f, uv, face_uv, part, cam, part_labels=("spine01",),
                           config=config, parts=True)
        fills[reach] = tex.layers
    layers = fills[0.1]
    covered = layers["covered"][..., 0] > 0
    points = layers["points"][covered]
    nz = (points[:, 2] - 0.0) / 0.5  # the sphere's outward normal's z
    grazing = (nz > 0.05) & (nz < 0.25)
    bounded, unbounded = fills[0.1]["fill"][covered][grazing], fills[None]["fill"][covered][grazing]
    assert grazing.sum() > 100
    assert np.abs(bounded - GREEN).max(axis=1).mean() < 30  # the completion: the garment
    assert np.abs(unbounded - GREEN).max(axis=1).mean() > 60  # the rim's red ran onto them


def test_texture_config_rejects_a_bad_local_reach():
    with pytest.raises(ConfigError, match=r"texture local_reach 0.0: give a normal component "
                                          r"in \(0, 2\], or none"):
        TextureConfig(local_reach=0.0)


def test_dominant_colour_is_the_mode_not_the_mean():
    from avatar.stages.texture import dominant_colour

    navy, gold, white = [20, 24, 60], [200, 170, 60], [250, 250, 250]
    colours = np.array([navy] * 70 + [gold] * 20 + [white] * 10, np.float32)
    colours += np.random.default_rng(0).normal(0, 4, colours.shape).astype(np.float32)
    got = dominant_colour(colours)
    assert np.abs(got - navy).max() < 4  # the cap's colour
    assert np.abs(colours.mean(axis=0) - navy).max() > 50  # the mean: a grey of none of them
    np.testing.assert_array_equal(dominant_colour(colours), got)


def _trunk(y0, y1, nx=41, ny=120):
    """Texels on a box-like trunk, front (z > 0) and back: (N, 3) on an x-by-y grid."""
    x, y = np.meshgrid(np.linspace(-0.2, 0.2, nx), np.linspace(y0, y1, ny))
    front = np.stack((x.ravel(), y.ravel(), np.full(x.size, 0.1)), axis=1)
    return np.concatenate([front, front * [1, 1, -1]])


def test_the_trunk_is_banded_in_height_across_torso_and_hips():
    """A top (grey) over trousers (black), hem at y = 1.0. The torso's front is seen down to
    0.8, the hips' front only above 1.02 (the rest hidden, as a hem over the hips hides it):
    the back of the hips takes each height's colour from the whole trunk, black below the
    hem, not the hips' own lowest seen band held down to its end."""
    grey, black = np.array([180, 180, 180.0]), np.array([15, 15, 15.0])
    torso, hips = _trunk(0.8, 1.5), _trunk(0.8, 1.05)
    points = np.concatenate([torso, hips])
    region = np.repeat([0, 1], [len(torso), len(hips)])
    colours = np.where((points[:, 1] > 1.0)[:, None], grey, black).astype(np.float32)
    front = points[:, 2] > 0
    weight = (front & ((region == 0) | (points[:, 1] > 1.02))).astype(np.float32)
    out, info = completion_colours(points, region, ("torso", "hips"), colours, weight)
    back_hips = (region == 1) & ~front
    assert np.abs(out[back_hips & (points[:, 1] < 0.85)] - black).max() < 12
    assert np.abs(out[back_hips & (points[:, 1] > 1.04)] - grey).max() < 30
    assert info["hips"]["source"] == "photo"


def test_the_back_of_the_trunk_takes_the_colours_of_its_sides():
    """An open black jacket over a white shirt: the shirt covers the middle 60% of the front.
    The back takes the jacket's black, read off the front's sides, not the mix of shirt and
    jacket that the whole front shows (``band_sides=0``); a garment only shaded darker at
    its sides keeps the whole band's colour."""
    white, black = np.array([240, 240, 240.0]), np.array([20, 20, 20.0])
    points = _trunk(1.0, 1.5)
    region = np.zeros(len(points), np.int64)
    colours = np.where((np.abs(points[:, 0]) < 0.12)[:, None], white, black).astype(np.float32)
    front = points[:, 2] > 0
    weight = front.astype(np.float32)
    sides, _ = completion_colours(points, region, ("torso",), colours, weight)
    middle, _ = completion_colours(points, region, ("torso",), colours, weight, band_sides=0.0)
    assert np.abs(sides[~front] - black).max() < 5
    assert np.abs(middle[~front] - black).min() > 60
    shade = 0.55 + 0.45 * np.cos(np.abs(points[:, 0]) / 0.2 * 1.2)  # darker at the sides
    lit = (np.array([200, 120, 90.0]) * shade[:, None]).astype(np.float32)
    shaded, _ = completion_colours(points, region, ("torso",), lit, weight)
    whole, _ = completion_colours(points, region, ("torso",), lit, weight, band_sides=0.0)
    np.testing.assert_allclose(shaded[~front], whole[~front])


def test_the_side_of_a_face_continues_the_skin_the_photo_shows():
    """A head seen from the front: skin shaded from light (its right) to dark (its left), a
    dark fringe on top. The unseen side continues each edge's own skin (harmonic: no step
    where the photo stops), stays within the seen skin's range (the fringe seeds nothing), and
    the seen skin is kept."""
    import trimesh

    from avatar.stages.texture import head_skin_field

    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    light, dark = np.array([230, 180, 150.0]), np.array([130, 95, 75.0])
    share = np.clip((v[:, 0] + 0.1) / 0.2, 0, 1)[:, None]
    colours = (dark + share * (light - dark)).astype(np.float32)
    fringe = v[:, 1] > 0.07
    colours[fringe] = (25, 20, 18)
    weight = (v[:, 2] > 0.04).astype(np.float32)
    corner = np.stack([np.arange(len(v))] * 3, axis=1)  # one texel on each vertex
    bary = np.tile([1.0, 0.0, 0.0], (len(v), 1))
    field = head_skin_field(v, colours, weight, np.ones(len(v), bool), f, corner, bary, len(v))
    skin = ~fringe & (weight > 0)
    np.testing.assert_allclose(field[skin], colours[skin], atol=1e-3)
    assert (field >= dark - 1e-3).all() and (field <= light + 1e-3).all()
    side = (np.abs(v[:, 2]) < 0.03) & (np.abs(v[:, 1]) < 0.05)  # just behind the seen edge
    left, right = side & (v[:, 0] < -0.07), side & (v[:, 0] > 0.07)
    assert field[left].mean() < field[right].mean() - 40  # each side its own edge's skin
    none = head_skin_field(v, colours, np.zeros(len(v), np.float32), np.ones(len(v), bool), f,
                           corner, bary, len(v))
    assert none is None


def _islands(count: int = 36, seed: int = 0):
    """A UV layout of ``count`` triangles, each alone in its cell of a grid: (uv, face_uv)."""
    rng = np.random.default_rng(seed)
    n = int(np.ceil(np.sqrt(count)))
    k = np.arange(count)
    origin = np.stack(((k % n) / n, (k // n) / n), axis=1)
    corners = rng.uniform(0.1, 0.9, (count, 3, 2)) / n
    uv = (origin[:, None, :] + corners).reshape(-1, 2).astype(np.float32)
    return uv, np.arange(3 * count, dtype=np.int64).reshape(-1, 3)


def test_a_subset_layout_is_the_layout_of_the_subset(tmp_path, monkeypatch):
    """Faces kept from a base (in another order) and faces not in it: the layout derived from
    the base's stored texels is the one rasterised for the mesh alone, where no kept face
    shares texels with a face cut away; the base's file is made once and read back."""
    from avatar.stages.texture import stored_layout, subset_layout, uv_layout

    monkeypatch.setenv("AVATAR_CACHE_DIR", str(tmp_path))
    uv, base = _islands(36)
    extra_uv, extra = _islands(4, seed=1)
    uv = np.concatenate((uv, 0.5 * extra_uv + 0.5))  # new triangles: over base cells too
    extra = extra + len(base) * 3
    face_uv = np.concatenate((base[::-2], extra, base[5:6]))  # with a repeated base face
    got = subset_layout(uv, face_uv, 64, base)
    want = uv_layout(uv, face_uv, 64)
    assert len(list(tmp_path.glob("uv_layout_64_*.npz"))) == 1
    # Where a new face overlaps a kept one, the later in this mesh's order holds the texel
    # in both (the repeated base face is last: it holds its texels over the new faces).
    for name in ("texel", "face", "bary", "gutter_source"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    texel, face, bary = stored_layout(uv, base, 64)
    ref = uv_layout(uv, base, 64)
    np.testing.assert_array_equal(texel, ref.texel)
    np.testing.assert_array_equal(face, ref.face)
    np.testing.assert_array_equal(bary, ref.bary)


def test_a_stored_layout_that_cannot_be_read_is_made_again(tmp_path, monkeypatch, caplog):
    from avatar.stages.texture import stored_layout, uv_layout

    uv, base = _islands(9)
    monkeypatch.setenv("AVATAR_CACHE_DIR", str(tmp_path / "a"))
    stored_layout(uv, base, 32)
    path, = (tmp_path / "a").glob("uv_layout_32_*.npz")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / path.name).write_bytes(b"not a zip file")
    monkeypatch.setenv("AVATAR_CACHE_DIR", str(tmp_path / "b"))
    with caplog.at_level("WARNING", logger="avatar.stages.texture"):
        texel, face, _ = stored_layout(uv, base, 32)
    assert "cannot be read" in caplog.text and "making it again" in caplog.text
    np.testing.assert_array_equal(texel, uv_layout(uv, base, 32).texel)
    with np.load(tmp_path / "b" / path.name) as z:  # the file was made again
        np.testing.assert_array_equal(z["face"], face)


def test_a_layout_that_cannot_be_stored_is_used_and_said(tmp_path, monkeypatch, caplog):
    import avatar.body.arrays as arrays
    from avatar.errors import DependencyError
    from avatar.stages.texture import stored_layout, uv_layout

    def refuse(path, data, what="the body model's array cache"):
        raise DependencyError(f"{what} cannot be written in {path.parent} (read-only)")

    monkeypatch.setattr(arrays, "write_npz_atomically", refuse)
    monkeypatch.setenv("AVATAR_CACHE_DIR", str(tmp_path))
    uv, base = _islands(9)
    with caplog.at_level("WARNING", logger="avatar.stages.texture"):
        texel, _, _ = stored_layout(uv, base, 32)
    assert "is not kept" in caplog.text and "read-only" in caplog.text
    np.testing.assert_array_equal(texel, uv_layout(uv, base, 32).texel)
    assert not list(tmp_path.glob("uv_layout_*"))
