"""Handles of closed surfaces: genus, pinched vertices, the shortest loop round a handle, and
the handles cut (avatar.geometry.topology)."""

import numpy as np
import pytest

from avatar.geometry.grid import grid_surface
from avatar.geometry.mesh import mesh_checks
from avatar.geometry.topology import (euler_characteristic, genus, remove_handles,
                                      shortest_handle_loop, split_pinched_vertices,
                                      vertex_manifold)


def torus(major: float = 1.0, minor: float = 0.25, n: int = 48, m: int = 16):
    """A closed torus about the z axis: (n * m, 3) vertices, (2 n m, 3) outward faces."""
    u, w = np.meshgrid(2 * np.pi * np.arange(n) / n, 2 * np.pi * np.arange(m) / m, indexing="ij")
    r = major + minor * np.cos(w)
    v = np.stack((r * np.cos(u), r * np.sin(u), minor * np.sin(w)), -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    a = i * m + j
    b = ((i + 1) % n) * m + j
    c = ((i + 1) % n) * m + (j + 1) % m
    d = i * m + (j + 1) % m
    f = np.concatenate((np.stack((a, b, c), -1).reshape(-1, 3),
                        np.stack((a, c, d), -1).reshape(-1, 3)))
    return v, f


def octahedron(centre=(0.0, 0.0, 0.0)):
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return v + np.asarray(centre), f


def ball_with_handle(cells: int = 48):
    """Marching cubes of a ball of radius 0.5 with a thin ring (tube radius 0.08) through
    its side, like a mug's handle: genus 1; world units, the grid spans [-1, 1]."""
    x = np.linspace(-1, 1, cells + 1)
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1)
    ball = np.linalg.norm(p, axis=-1) - 0.5
    q = p - np.array([0.55, 0.0, 0.0])  # ring in the x-y plane round (0.55, 0, 0)
    ring = np.hypot(np.hypot(q[..., 0], q[..., 1]) - 0.3, q[..., 2]) - 0.08
    inside = -np.minimum(ball, ring)  # > 0 inside, as grid_surface takes occupancy
    return grid_surface(inside, np.array([-1.0, -1.0, -1.0]), 2.0 / cells)


def test_genus_of_sphere_torus_and_two_tori():
    v, f = octahedron()
    assert euler_characteristic(f) == 2 and genus(f) == 0
    tv, tf = torus()
    assert euler_characteristic(tf) == 0 and genus(tf) == 1
    two = np.concatenate((tf, tf + len(tv)))
    assert genus(two) == 2


def test_pinched_vertex_split_into_one_per_fan():
    a_v, a_f = octahedron()
    b_v, b_f = octahedron((2.0, 0.0, 0.0))  # its vertex 1 at (1, 0, 0) is a's vertex 0
    b_f = np.where(b_f == 1, 0, b_f + len(a_v))
    v = np.concatenate((a_v, b_v))
    f = np.concatenate((a_f, b_f))
    assert euler_characteristic(f) == 3  # one vertex short of two spheres
    v2, f2, split = split_pinched_vertices(v, f)
    assert split == 1 and len(v2) == len(v) + 1
    assert euler_characteristic(f2) == 4 and genus(f) == 0
    np.testing.assert_array_equal(v2[-1], v[0])  # the copy sits where the pinch was
    assert mesh_checks(v2, f2)["watertight"]
    same, fs, none = split_pinched_vertices(a_v, a_f)
    assert none == 0 and np.array_equal(fs, a_f) and np.array_equal(same, a_v)


def test_a_piece_held_at_a_corner_only_is_dropped():
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=1)  # 80 faces
    bv, bf = np.asarray(ball.vertices), np.asarray(ball.faces, np.int64)
    ov, of = octahedron(bv[0] + [1.0, 0.0, 0.0])  # its vertex 1 at the ball's vertex 0
    of = np.where(of == 1, 0, of + len(bv))
    v, f = np.concatenate((bv, ov)), np.concatenate((bf, of))
    out_v, out_f, report = vertex_manifold(v, f)
    assert report == {"split": 1, "dropped_faces": 8}
    np.testing.assert_array_equal(out_f, bf)  # the ball, as it was numbered
    np.testing.assert_array_equal(out_v, bv)
    same_v, same_f, none = vertex_manifold(bv, bf)
    assert none == {"split": 0, "dropped_faces": 0} and np.array_equal(same_f, bf)


def test_shortest_loop_of_a_torus_goes_round_the_tube():
    v, f = torus(minor=0.25, n=48, m=16)
    loop = shortest_handle_loop(v, f)
    around_tube = 16 * 2 * 0.25 * np.sin(np.pi / 16)  # the meridian polygon's perimeter
    assert loop.length == pytest.approx(around_tube, rel=0.02)
    e = loop.edges
    np.testing.assert_array_equal(e[:, 1], np.roll(e[:, 0], -1))  # a closed walk
    assert len(np.unique(e[:, 0])) == len(e)  # a simple one
    assert shortest_handle_loop(*octahedron()) is None


def test_torus_cut_into_a_sphere():
    v, f = torus()
    parting, report = remove_handles(v, f, max_length=5.0)
    assert report["genus_before"] == 1 and report["genus_after"] == 0 and report["cut"] == 1
    assert report["caps"] == 2
    checks = mesh_checks(parting.vertices, parting.faces)
    assert checks["watertight"] and checks["components"] == 1
    assert genus(parting.faces) == 0 and len(parting.caps) == 2
    kept = len(parting.kept)
    assert parting.faces[~parting.cap_faces].max() < kept  # kept faces use kept vertices
    assert parting.cap_faces.sum() == sum(len(c) for c in parting.caps)  # one fan per cap


def test_handle_too_long_is_kept_and_said():
    v, f = torus()
    parting, report = remove_handles(v, f, max_length=0.5)
    assert parting is None and report["genus_after"] == 1 and "over 0.5" in report["reason"]
    parting, report = remove_handles(*octahedron(), max_length=1.0)
    assert parting is None and report == {"genus_before": 0, "genus_after": 0, "cut": 0,
                                           "loop_lengths": [], "caps": 0}


def test_mug_handle_is_cut_through_its_thin_ring():
    v, f = ball_with_handle()
    assert genus(f) == 1
    parting, report = remove_handles(v, f, max_length=1.0)
    assert report["genus_after"] == 0 and genus(parting.faces) == 0
    # The shortest loop goes round the ring's tube (2 pi 0.08 = 0.50), not round its hole.
    assert report["loop_lengths"][0] < 0.6
    checks = mesh_checks(parting.vertices, parting.faces)
    assert checks["watertight"] and checks["components"] == 1 and checks["volume_m3"] > 0
    again, _ = remove_handles(v, f, max_length=1.0)
    np.testing.assert_array_equal(again.faces, parting.faces)
    np.testing.assert_array_equal(again.vertices, parting.vertices)


def test_random_blobs_with_rings_stay_one_closed_surface_of_the_genus_reported():
    """Unions of balls and tori at random (genus 0-6 after marching cubes): cutting handles
    never opens, splits or miscounts the surface, and leaves few handles (a handle whose
    shortest loop runs through an earlier cut's cap is left, and said)."""
    from avatar.errors import MeshError
    from avatar.geometry.grid import largest

    rng = np.random.default_rng(0)
    x = np.linspace(-1, 1, 41)
    p = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1)
    genera, left = [], 0
    for _ in range(20):
        field = np.full(p.shape[:3], np.inf)
        for _ in range(rng.integers(1, 4)):
            field = np.minimum(field, np.linalg.norm(p - rng.uniform(-0.4, 0.4, 3), axis=-1)
                               - rng.uniform(0.15, 0.35))
        for _ in range(rng.integers(0, 4)):
            q = p - rng.uniform(-0.4, 0.4, 3)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            h = q @ axis
            radial = np.linalg.norm(q - h[..., None] * axis, axis=-1)
            field = np.minimum(field, np.hypot(radial - rng.uniform(0.2, 0.4), h)
                               - rng.uniform(0.05, 0.1))
        try:
            v, f = grid_surface(-field, np.array([-1.0, -1.0, -1.0]), 2 / 40)
        except MeshError:
            continue
        v, f, _ = vertex_manifold(v, largest(f))
        genera.append(genus(f))
        parting, report = remove_handles(v, f, max_length=10.0)
        out_v, out_f = (v, f) if parting is None else (parting.vertices, parting.faces)
        checks = mesh_checks(out_v, out_f)
        assert checks["watertight"] and checks["components"] == 1, report
        assert genus(out_f) == report["genus_after"] == report["genus_before"] - report["cut"]
        assert report["genus_after"] == 0 or report["reason"]
        left += report["genus_after"] > 0
    assert len(genera) >= 15 and max(genera) >= 3  # the cases do have several handles
    assert left <= 0.2 * len(genera)
