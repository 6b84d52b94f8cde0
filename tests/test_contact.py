"""Parting a surface where two body parts touch (avatar.geometry.contact).

The body here is a C: a tube bent round a circle with a gap of 1 cm between its ends, so the
ends are 1 cm apart in space and about 88 cm apart along the body. The reconstructed surface is
the same tube grown by 1.5 cm, whose ends fuse into a ring: a forearm resting on the waist.
"""

from __future__ import annotations

import numpy as np
import pytest

from avatar.geometry.contact import body_graph, contact_edges, part_at_contacts, part_contacts
from avatar.geometry.mesh import mesh_checks, unique_edges

RING_M, TUBE_M, GAP_M = 0.15, 0.03, 0.01


def _c_field(radius: float, gap: float = GAP_M, cell: float = 0.004):
    """Marching cubes of the C-tube of ``radius`` round a circle of RING_M in the z = 0 plane,
    open by ``gap`` metres at +x (chord)."""
    from skimage.measure import marching_cubes

    half = np.arcsin(gap / 2 / RING_M) + np.arcsin(TUBE_M / RING_M)  # the body's end caps
    span = RING_M + TUBE_M + 0.03
    axis = np.arange(-span, span + cell, cell)
    x, y, z = np.meshgrid(axis, axis, np.arange(-0.06, 0.06 + cell, cell), indexing="ij")
    angle = np.arctan2(y, x)
    # Nearest point of the arc |angle| >= half: on the circle where the angle is on the arc,
    # else the arc's nearer end.
    on_arc = np.abs(angle) >= half
    end = np.where(angle >= 0, half, -half)
    ca = np.where(on_arc, np.cos(angle), np.cos(end))
    sa = np.where(on_arc, np.sin(angle), np.sin(end))
    d = np.sqrt((x - RING_M * ca) ** 2 + (y - RING_M * sa) ** 2 + z ** 2)
    v, f, _, _ = marching_cubes(radius - d, level=0.0, spacing=(cell, cell, cell))
    v = v + np.array([-span, -span, -0.06])
    return v, f[:, ::-1].astype(np.int64)  # outward


@pytest.fixture(scope="module")
def c_body():
    body = _c_field(TUBE_M)
    surface = _c_field(TUBE_M + 0.015)
    return body, surface


def _nearest(surface_v, body_v, body_f):
    """The body vertex nearest each surface vertex (its closest point's largest corner)."""
    from avatar.geometry.barycentric import barycentric
    from avatar.geometry.closest import closest_points

    distance, face, closest = closest_points(surface_v, body_v, body_f)
    bary = barycentric(closest, np.asarray(body_v, np.float64)[np.asarray(body_f)[face]])
    return np.asarray(body_f)[face, bary.argmax(axis=1)], distance


def _euler(v, f):
    return len(v) - len(unique_edges(f)) + len(f)


def test_the_fixture_is_a_c_body_and_a_fused_ring(c_body):
    (bv, bf), (sv, sf) = c_body
    assert mesh_checks(bv, bf)["watertight"] and _euler(bv, bf) == 2  # a sphere's topology
    assert mesh_checks(sv, sf)["watertight"] and _euler(sv, sf) == 0  # a torus: the ends fused


def test_contacts_are_where_the_ends_touch_and_nowhere_else(c_body):
    (bv, bf), (sv, sf) = c_body
    nearest, _ = _nearest(sv, bv, bf)
    contacts = contact_edges(sv, sf, nearest, bv, bf, bound=0.08)
    assert len(contacts) > 0
    mid = sv[contacts].mean(axis=1)
    assert np.all(mid[:, 0] > RING_M - TUBE_M - 0.02)  # at the gap (+x), within the tube
    assert np.all(np.abs(mid[:, 1]) < 0.03)
    # The body itself has no contact: each of its edges joins neighbours on the body.
    assert len(contact_edges(bv, bf, np.arange(len(bv)), bv, bf, bound=0.08)) == 0


def test_parting_cuts_the_ring_into_one_closed_surface_with_two_caps(c_body):
    (bv, bf), (sv, sf) = c_body
    nearest, _ = _nearest(sv, bv, bf)
    parting, report = part_at_contacts(sv, sf, nearest, bv, bf, bound=0.08)
    assert parting is not None, report
    checks = mesh_checks(parting.vertices, parting.faces)
    assert checks["watertight"] and checks["components"] == 1
    assert _euler(parting.vertices, parting.faces) == 2  # the handle is gone: a sphere again
    assert len(parting.caps) == 2 and report["caps"] == 2
    assert checks["volume_m3"] > 0  # caps wound outwards, as the rest
    # Each cap closes one end: its loop lies on one side of the gap (y > 0 or y < 0).
    for loop in parting.caps:
        y = parting.vertices[loop, 1]
        assert np.all(y > 0) or np.all(y < 0)
    # The kept vertices are the input's; only those next to the caps moved (the rims rounded),
    # by less than a centimetre.
    moved = np.linalg.norm(parting.vertices[:len(parting.kept)] - sv[parting.kept], axis=1)
    assert moved.max() < 0.01 and (moved > 0).mean() < 0.1


def test_parting_pulls_no_web_when_the_ends_move_apart(c_body):
    """Skinned along the C (each point lifted out of its plane in proportion to how far round
    the ring its body point lies, so the upper end rises 10 cm and the lower stays): the fused
    ring's bridge stretches many times; parted, no edge stretches 2x (edges of a millimetre or
    more: marching cubes leaves slivers a few micrometres long whose ratio means nothing)."""
    from avatar.eval.repose import edge_stretch

    (bv, bf), (sv, sf) = c_body
    nearest, _ = _nearest(sv, bv, bf)
    parting, _ = part_at_contacts(sv, sf, nearest, bv, bf, bound=0.08)
    # 0 at the lower end (angle just below 2 pi), 1 at the upper end (angle just above 0).
    angle = np.mod(np.arctan2(bv[:, 1], bv[:, 0]), 2 * np.pi)
    share = 1.0 - angle / (2 * np.pi)

    def moved(v, t):
        out = np.array(v, np.float64)
        out[:, 2] += 0.10 * t
        return out

    t = share[nearest]
    def real(v, f):
        e = unique_edges(f)
        return np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) >= 1e-3

    before = edge_stretch(sv, moved(sv, t), sf)[real(sv, sf)]
    assert before.max() > 4
    k = len(parting.kept)
    caps = np.array([t[parting.kept[loop]].mean() for loop in parting.caps])
    tp = np.r_[t[parting.kept], caps]
    after = edge_stretch(parting.vertices, moved(parting.vertices, tp), parting.faces)
    assert after[real(parting.vertices, parting.faces)].max() < 2


def test_nothing_to_part_is_said_so():
    bv, bf = _c_field(TUBE_M, gap=0.08)  # ends 8 cm apart
    sv, sf = _c_field(TUBE_M + 0.01, gap=0.08)  # grown 1 cm: still apart
    nearest, _ = _nearest(sv, bv, bf)
    parting, report = part_at_contacts(sv, sf, nearest, bv, bf, bound=0.08)
    assert parting is None and report["reason"] == "no contact" and report["contacts"] == 0


def test_a_hole_along_two_parts_gets_one_cap_per_part():
    """A hole's loop of 10 vertices labelled by two groups: its two runs are closed by two
    polygons that cover every loop edge once and share one seam edge, in opposite directions."""
    from avatar.geometry.contact import cap_polygons

    loop = np.arange(10)
    groups = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 0])
    polys = cap_polygons(loop, groups)
    assert len(polys) == 2
    first, second = polys
    np.testing.assert_array_equal(first, [4, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(second, [9, 0, 1, 2, 3, 4])
    # Every loop edge is covered once, and the seam (9, 4) twice in opposite directions.
    edges = [(p[i], p[(i + 1) % len(p)]) for p in polys for i in range(len(p))]
    loop_edges = [(loop[i], loop[(i + 1) % 10]) for i in range(10)]
    assert all(edges.count(e) == 1 for e in loop_edges)
    extra = [e for e in edges if e not in loop_edges]
    assert sorted(extra) == [(4, 9), (9, 4)]
    assert len(cap_polygons(loop, np.zeros(10, int))) == 1  # one part: one cap
    assert len(cap_polygons(loop, np.array([0, 1] * 5))) == 1  # no two clean runs: one cap


def test_part_contacts_keeps_a_surface_whose_cut_would_cut_a_piece_loose():
    """Two spheres fused by a neck over a body of two separate spheres: their only link is
    the contact, so parting would leave two pieces; the bands go back and nothing is parted."""
    import trimesh

    a = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    b = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    b.apply_translation([0.101, 0, 0])
    body = trimesh.util.concatenate([a, b])
    bv, bf = np.asarray(body.vertices), np.asarray(body.faces, np.int64)
    from skimage.measure import marching_cubes

    cell = 0.004
    axis = np.arange(-0.08, 0.19, cell)
    x, y, z = np.meshgrid(axis, axis - 0.05, axis - 0.05, indexing="ij")
    grown = 0.058 - np.minimum(np.sqrt(x ** 2 + y ** 2 + z ** 2),
                               np.sqrt((x - 0.101) ** 2 + y ** 2 + z ** 2))
    sv, sf, _, _ = marching_cubes(grown, 0.0, spacing=(cell,) * 3)
    sv = sv + np.array([-0.08, -0.13, -0.13])
    sf = sf[:, ::-1].astype(np.int64)
    nearest, _ = _nearest(sv, bv, bf)
    contacts = contact_edges(sv, sf, nearest, bv, bf, bound=0.08)
    assert len(contacts) > 0  # the two spheres are not joined along the body at all
    assert part_contacts(sv, sf, contacts) is None
    parting, report = part_at_contacts(sv, sf, nearest, bv, bf, bound=0.08)
    assert parting is None and report["reason"].startswith("no cut leaves one closed surface")


def test_body_graph_lengths():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]], float)
    g = body_graph(v, np.array([[0, 1, 2]]))
    assert g[0, 1] == 1 and g[1, 0] == 1 and g[0, 2] == 2
    assert g[1, 2] == pytest.approx(np.sqrt(5))


def _folded_strip(path: np.ndarray, width: float):
    """A body strip along (P, 2) ``path`` points (the z = 0 row) and the same path ``width``
    higher in z: (2P, 3) vertices, faces two per step."""
    n = len(path)
    bv = np.concatenate((np.c_[path, np.zeros(n)], np.c_[path, np.full(n, width)]))
    bf = np.concatenate([[[i, i + 1, n + i], [i + 1, n + i + 1, n + i]] for i in range(n - 1)])
    return bv, bf


def test_an_edge_between_two_limbs_is_a_contact_at_the_shorter_bound():
    """A body strip folded into a U (1 cm steps: 3 cm along x, 1 cm up, 3 cm back; two rows 1
    cm apart in z): its vertices 0 and 7 are 1 cm apart in space and 7 cm along the body. A
    surface triangle whose corners lie on them is a contact at a bound of 5 cm, not at 8 cm;
    at 8 cm with 5 cm across limbs, it is one when its ends lie on two limbs."""
    bv, bf = _folded_strip(np.array([[0, 0], [1, 0], [2, 0], [3, 0], [3, 1], [2, 1], [1, 1],
                                     [0, 1]]) * 0.01, 0.01)
    sv = np.array([[0.0, 0.004, 0.005], [0.0, 0.006, 0.005], [0.003, 0.005, 0.005]])
    sf = np.array([[0, 1, 2]])
    nearest = np.array([0, 7, 7])
    assert len(contact_edges(sv, sf, nearest, bv, bf, bound=0.08)) == 0
    assert len(contact_edges(sv, sf, nearest, bv, bf, bound=0.05)) == 2
    one_limb = contact_edges(sv, sf, nearest, bv, bf, bound=0.08, groups=np.zeros(3, int),
                             across=0.05)
    two_limbs = contact_edges(sv, sf, nearest, bv, bf, bound=0.08,
                              groups=np.array([2, 1, 1]), across=0.05)
    assert len(one_limb) == 0
    np.testing.assert_array_equal(two_limbs, [[0, 1], [0, 2]])


def test_the_bound_across_limbs_holds_for_coarse_bodies_too():
    """The same fold on a coarse strip (2.5 cm steps: vertices 0 and 3 are 2.5 cm apart in
    space, 7.5 cm along three body edges): three edges each shorter than 8 / 3 cm put the pair
    within 8 cm without a search, but not within the 5 cm across limbs, so the search decides."""
    bv, bf = _folded_strip(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * 0.025, 0.025)
    sv = np.array([[0.0, 0.011, 0.01], [0.0, 0.014, 0.01], [0.003, 0.012, 0.01]])
    sf = np.array([[0, 1, 2]])
    nearest = np.array([0, 3, 3])
    assert len(contact_edges(sv, sf, nearest, bv, bf, bound=0.08)) == 0
    two_limbs = contact_edges(sv, sf, nearest, bv, bf, bound=0.08,
                              groups=np.array([2, 1, 1]), across=0.05)
    np.testing.assert_array_equal(two_limbs, [[0, 1], [0, 2]])
