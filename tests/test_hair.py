"""The hair stage: the head's shell from the silhouette, on analytic heads (a sphere seen by an
orthographic camera, its silhouette a disc), and the harmonic fill it blends with."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from avatar.geometry.camera import Camera
from avatar.geometry.mesh import face_normals, harmonic_fill, mesh_checks
from avatar.stages.hair import BINS, fitted_skull, hair_shell, head_weights

R = 0.1  # the skull's radius, metres
SCALE = 1000.0  # pixels per metre


def _sphere():
    s = trimesh.creation.icosphere(subdivisions=4, radius=R)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _camera(size=400, cy=None):
    return Camera(scale=SCALE, cx=size / 2, cy=size / 2 if cy is None else cy, width=size,
                  height=size)


def _disc(radius_m, size=400, cy=None):
    yy, xx = np.mgrid[:size, :size] + 0.5
    cy = size / 2 if cy is None else cy
    return (xx - size / 2) ** 2 + (yy - cy) ** 2 <= (radius_m * SCALE) ** 2


def _from_up(v):
    """Degrees between straight up and each vertex's direction in the image plane."""
    return np.degrees(np.arctan2(np.abs(v[:, 0]), v[:, 1]))


def test_a_disc_wider_than_the_skull_gives_a_shell_of_its_margin():
    v, f = _sphere()
    head = np.ones(len(v))
    shell = hair_shell(v, v, f, head, _disc(R + 0.03), _camera())
    r = np.linalg.norm(shell.vertices, axis=1)
    # read directions well above the taper: the rim thickness is the disc's margin (to a pixel)
    angles = (np.arange(BINS) + 0.5) * 360 / BINS
    upper = np.abs(((angles - 90) + 180) % 360 - 180) <= 90
    np.testing.assert_allclose(shell.thickness[upper], 0.03, atol=0.0015)
    assert shell.measured[upper].all() and not shell.measured[~upper].all()
    # the outline above the ears, the crown and the back of the head take it; the face side
    # of the sphere is not a face here (no face weight), so the shell covers it too
    top = (v[:, 1] > 0.5 * R)
    np.testing.assert_allclose(r[top], R + 0.03, atol=0.002)
    back = (v[:, 2] < -0.9 * R) & (v[:, 1] >= 0)
    np.testing.assert_allclose(r[back], R + 0.03, atol=0.002)
    # below the centre the shell thins towards the nape, never beyond the margin
    assert r.max() <= R + 0.03 + 0.002
    # nothing below the nape fade
    np.testing.assert_allclose(r[v[:, 1] < -0.76 * R], R, atol=1e-6)
    # radial, so no face turns over, and the topology is untouched
    n0, n1 = face_normals(v, f), face_normals(shell.vertices.astype(np.float64), f)
    assert ((n0 * n1).sum(axis=1) > 0.5).all()
    assert mesh_checks(shell.vertices, f)["watertight"]


def test_the_face_keeps_its_place():
    v, f = _sphere()
    face = np.clip((v[:, 2] / R - 0.5) / 0.3, 0.0, 1.0)  # 1 on the front cap
    shell = hair_shell(v, v, f, np.ones(len(v)), _disc(R + 0.03), _camera(), face_weight=face)
    moved = np.linalg.norm(shell.vertices - v, axis=1)
    assert moved[face >= 1.0].max() < 1e-6
    assert moved[(v[:, 2] < 0) & (v[:, 1] > 0)].min() > 0.005


def test_thickness_is_capped_and_shrinking_bounded():
    v, f = _sphere()
    wide = hair_shell(v, v, f, np.ones(len(v)), _disc(R + 0.3, size=1200),
                      _camera(size=1200), max_thickness=0.05)
    assert wide.thickness.max() == pytest.approx(0.05, abs=1e-9)
    narrow = hair_shell(v, v, f, np.ones(len(v)), _disc(R - 0.04), _camera(), max_shrink=0.01)
    assert narrow.thickness.min() == pytest.approx(-0.01, abs=1e-9)
    # the back and the crown, unseen, do not take the outline's shrink (only the outline's
    # share, |u_xy|^2, near the outline)
    r = np.linalg.norm(narrow.vertices, axis=1)
    assert r[v[:, 2] < -0.99 * R].min() >= R - 0.0005


def test_directions_cut_by_the_frame_take_their_neighbours_thickness():
    v, f = _sphere()
    # the head's centre 110 px below the photo's top: the disc (130 px) leaves the photo
    cam, mask = _camera(cy=110), _disc(R + 0.03, cy=110)
    shell = hair_shell(v, v, f, np.ones(len(v)), mask, cam)
    angles = (np.arange(BINS) + 0.5) * 360 / BINS
    up = np.abs(angles - 90) < 10
    assert not shell.measured[up].any()
    assert shell.measured[np.abs(angles - 180) < 20].all()
    np.testing.assert_allclose(shell.thickness[up], 0.03, atol=0.003)


def test_another_part_of_the_body_stops_the_hair():
    """A raised hand beside the head is in the mask but is the body's, not hair."""
    v, f = _sphere()
    hand = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    hv = np.asarray(hand.vertices) + [R + 0.035, 0.0, 0.0]
    verts = np.concatenate((v, hv))
    faces = np.concatenate((f, np.asarray(hand.faces) + len(v)))
    head = np.concatenate((np.ones(len(v)), np.zeros(len(hv))))
    yy, xx = np.mgrid[:400, :400] + 0.5
    hand_px = (np.abs(xx - 200 - (R + 0.035) * SCALE) < 25) & (np.abs(yy - 200) < 25)
    mask = _disc(R + 0.01) | hand_px  # the hand's region is in the mask as well
    shell = hair_shell(verts, verts, faces, head, mask, _camera())
    angles = (np.arange(BINS) + 0.5) * 360 / BINS
    right = (angles < 8) | (angles > 352)
    assert shell.thickness[right].max() < 0.012  # the 1 cm margin, not the 6 cm to the hand's end
    np.testing.assert_array_equal(shell.vertices[len(v):], hv.astype(np.float32))


def test_deterministic():
    v, f = _sphere()
    a = hair_shell(v, v, f, np.ones(len(v)), _disc(R + 0.02), _camera())
    b = hair_shell(v, v, f, np.ones(len(v)), _disc(R + 0.02), _camera())
    np.testing.assert_array_equal(a.vertices, b.vertices)


def test_the_neck_blends_without_a_ledge():
    """Below the head (skin weight under 0.25) nothing moves; between, the change is the
    harmonic fill, inside the range of the head's own."""
    v, f = _sphere()
    head = np.clip((v[:, 1] / R + 0.2) / 0.6, 0.0, 1.0)  # 1 on top, 0 below the equator
    shell = hair_shell(v, v, f, head, _disc(R + 0.03), _camera())
    move = np.linalg.norm(shell.vertices - v, axis=1)
    assert move[head <= 0.25].max() < 1e-6  # float32 positions
    band = (head > 0.25) & (head < 0.9)
    assert 0 < move[band].max() <= move[head >= 0.9].max() + 1e-9


def test_harmonic_fill_keeps_fixed_values_and_the_maximum_principle():
    v, f = _sphere()
    values = np.where(v[:, 1:2] > 0, 1.0, -1.0) * np.ones((1, 2))
    free = np.abs(v[:, 1]) < 0.5 * R
    out = harmonic_fill(f, values, free)
    np.testing.assert_array_equal(out[~free], values[~free])
    assert out[free].min() >= -1 - 1e-9 and out[free].max() <= 1 + 1e-9
    # symmetric about the equator: the fill there is ~0
    assert np.abs(out[np.abs(v[:, 1]) < 0.02 * R]).max() < 0.1
    const = harmonic_fill(f, np.full(len(v), 0.3), free)
    np.testing.assert_allclose(const, 0.3, atol=1e-6)


def test_head_weights_sum_the_head_and_the_bones_below_it():
    parents = np.array([-1, 0, 1, 2, 2])  # root, neck, head, eye.L, eye.R
    idx = np.array([[0, 1], [1, 2], [3, 4], [2, 0]])
    w = np.array([[0.5, 0.5], [0.3, 0.7], [0.6, 0.4], [0.9, 0.1]])
    np.testing.assert_allclose(head_weights(idx, w, parents, 2), [0.0, 0.7, 1.0, 0.9])


def test_fitted_skull_takes_the_face_models_head_on_the_head_only():
    naked = np.zeros((4, 3))
    head = np.array([0.0, 0.5, 1.0, 1.0])
    placed = np.ones((3, 3))
    skull = fitted_skull(naked, head, placed, np.array([1, 2, 3]))
    assert skull[0].tolist() == [0, 0, 0] and skull[2].tolist() == [1, 1, 1]
    assert 0 < skull[1, 0] < 1


def test_the_skull_radius_of_a_sphere_is_its_radius_and_ignores_a_bump():
    from avatar.stages.hair import skull_radius

    v, f = _sphere()
    r = np.linalg.norm(v, axis=1)
    u = v / r[:, None]
    np.testing.assert_allclose(skull_radius(u, r, u), R, atol=1e-9)
    bumped = r + 0.02 * np.exp(-np.sum((u - [1.0, 0, 0]) ** 2, axis=1) / 0.02)  # an ear
    assert skull_radius(u, bumped, u).max() < R + 0.008


def _eared(height=0.025):
    """The sphere with an ear-like bump (``height`` metres) on its +X side, at the eyes'
    height: vertices (N, 3), faces, the bump's vertices (N,) bool."""
    v, f = _sphere()
    u = v / np.linalg.norm(v, axis=1)[:, None]
    bump = np.exp(-np.sum((u - [1.0, 0, 0]) ** 2, axis=1) / 0.01)
    return v + (height * bump)[:, None] * u, f, bump > 0.5


def test_thick_hair_presses_the_ears_in_thin_hair_leaves_them():
    v, f, ear = _eared()
    head = np.ones(len(v))
    r0 = np.linalg.norm(v, axis=1)
    for cover, kept in ((0.02, 0.2), (0.0, 1.0)):
        shell = hair_shell(v, v, f, head, _disc(R + 0.03), _camera(), ear_cover=cover)
        r = np.linalg.norm(shell.vertices, axis=1)
        top = ear & (r0 > R + 0.02)  # the ear's tip, 2-2.5 cm above the skull
        height = r[top] - (R + shell.thickness.max())  # above the shell there
        assert (height <= kept * (r0[top] - R) + 0.004).all()
        n0, n1 = face_normals(v, f), face_normals(shell.vertices.astype(np.float64), f)
        assert ((n0 * n1).sum(axis=1) > 0.0).all()  # no face turns over
    # hair of a few millimetres presses little (the ear's outline, narrower than the disc,
    # is the silhouette's to set in both)
    tip = ear & (r0 > R + 0.02)
    pressed, riding = (np.linalg.norm(hair_shell(v, v, f, head, _disc(R + 0.005), _camera(),
                                                 ear_cover=c).vertices[tip], axis=1)
                       for c in (0.02, 0.0))
    assert (riding - pressed).max() < 0.004
