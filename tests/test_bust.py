"""The bust (avatar.stages.bust): a plane cut across the torso, closed with a flat base."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from avatar.errors import MeshError
from avatar.geometry.mesh import mesh_checks
from avatar.records import Surface
from avatar.stages.bust import BustCut, cut_surface

UP = np.array([0.0, 1.0, 0.0])


def _surface(mesh: trimesh.Trimesh, morphs: int = 0) -> Surface:
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int64)
    rng = np.random.default_rng(0)
    weights = rng.random((len(v), 4)).astype(np.float32)
    weights /= weights.sum(axis=1, keepdims=True)
    return Surface(vertices=v, faces=f, uv=rng.random((3 * len(f), 2)).astype(np.float32),
                   face_uv=np.arange(3 * len(f)).reshape(-1, 3), face_part=np.full(len(f), 7),
                   joints=rng.integers(0, 9, (len(v), 4)).astype(np.uint16), weights=weights,
                   morph_names=tuple(f"m{i}" for i in range(morphs)),
                   morph_deltas=rng.normal(0, 1e-3, (morphs, len(v), 3)).astype(np.float32)
                   if morphs else None)


def test_a_cut_sphere_is_a_closed_cap_of_the_right_volume():
    r, y0 = 0.5, 0.1
    bust, cut = cut_surface(_surface(trimesh.creation.icosphere(5, radius=r), morphs=2),
                            BustCut(origin=y0 * UP, normal=UP, depth_m=0.0, reason="test"))
    checks = mesh_checks(bust.vertices, bust.faces)
    assert checks["watertight"] and checks["edge_manifold"] and checks["components"] == 1
    assert cut.loops == 1 and cut.dropped_faces == 0
    h = r - y0
    assert checks["volume_m3"] == pytest.approx(np.pi * h * h * (3 * r - h) / 3, rel=0.01)
    assert bust.vertices[:, 1].min() == pytest.approx(y0, abs=1e-6)  # a flat base
    base = np.abs(bust.vertices[:, 1] - y0) < 1e-6
    assert base.sum() > 50
    # Every attribute follows the vertices and faces.
    assert len(bust.joints) == len(bust.weights) == len(bust.vertices)
    assert bust.morph_deltas.shape == (2, len(bust.vertices), 3)
    assert len(bust.face_uv) == len(bust.face_part) == len(bust.faces)
    np.testing.assert_allclose(bust.weights.sum(axis=1), 1.0, atol=1e-6)


def test_pieces_cut_off_the_bust_are_dropped_and_counted():
    body = trimesh.creation.icosphere(4, radius=0.5)
    hand = trimesh.creation.icosphere(2, radius=0.1)
    hand.apply_translation([1.5, 0.05, 0.0])  # crosses the plane, apart from the body
    mesh = trimesh.util.concatenate([body, hand])
    bust, cut = cut_surface(_surface(mesh), BustCut(origin=0.0 * UP, normal=UP, depth_m=0.0,
                                                    reason="test"))
    assert cut.dropped_faces > 0 and cut.loops == 1
    assert mesh_checks(bust.vertices, bust.faces)["components"] == 1
    assert bust.vertices[:, 0].max() < 0.6


def test_a_tilted_torso_is_cut_across_its_axis():
    n = np.array([0.3, 1.0, 0.0]) / np.linalg.norm([0.3, 1.0, 0.0])
    bust, _ = cut_surface(_surface(trimesh.creation.box(extents=(0.4, 1.0, 0.3))),
                          BustCut(origin=np.zeros(3), normal=n, depth_m=0.0, reason="test"))
    assert ((bust.vertices @ n) >= -1e-6).all()
    assert mesh_checks(bust.vertices, bust.faces)["watertight"]


def test_a_plane_above_everything_is_a_mesh_error():
    with pytest.raises(MeshError, match="no surface above it"):
        cut_surface(_surface(trimesh.creation.icosphere(2)),
                    BustCut(origin=5.0 * UP, normal=UP, depth_m=0.0, reason="test"))
