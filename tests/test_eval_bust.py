"""``scripts/evaluate_faces.py``'s bust measure on a synthetic head's own surfaces: the truth
scores no stray surface, the same body dressed 5 cm outwards scores nearly all of it stray,
and the cap of a bust (inside the true torso) counts as inside."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from script_loader import load_script


@pytest.fixture(scope="module")
def head():
    from avatar.synth.heads import head_mesh, load_head_model, sample_head

    return head_mesh(sample_head(900000), load_head_model(), levels=0)


def _whole(head, body_vertices):
    """The head with other body vertices, as one mesh, and its landmarks."""
    v, f = dataclasses.replace(head, body_vertices=body_vertices).surface()
    return v, f, head.landmarks_3d.astype(np.float64)


def test_the_true_body_has_no_stray_bust(head):
    ef = load_script("evaluate_faces")
    v, f, lm = _whole(head, head.body_vertices)
    res = ef.bust_score(v, f, lm, head)
    assert res["samples"] > 500
    assert res["outside_share"] == 0.0 and res["outside_p90_mm"] < 1.0


def test_a_body_dressed_5_cm_outwards_is_stray_and_a_shrunk_one_is_not(head):
    ef = load_script("evaluate_faces")
    out = head.body_vertices + 0.05 * head.body_normals
    res = ef.bust_score(*_whole(head, out), head)
    assert res["outside_share"] > 0.8 and 40.0 < res["outside_p90_mm"] < 60.0
    inside = head.body_vertices - 0.02 * head.body_normals  # a bust's cap lies inside too
    res = ef.bust_score(*_whole(head, inside), head)
    assert res["outside_share"] == 0.0


def test_a_prediction_moved_with_its_landmarks_scores_the_same(head):
    """The landmark similarity takes out where the prediction stands and how large it is."""
    from scipy.spatial.transform import Rotation

    ef = load_script("evaluate_faces")
    v, f, lm = _whole(head, head.body_vertices + 0.05 * head.body_normals)
    r = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    moved = 1.3 * v @ r.T + np.array([0.3, -1.0, 2.0])
    a = ef.bust_score(v, f, lm, head)
    b = ef.bust_score(moved, f, 1.3 * lm @ r.T + np.array([0.3, -1.0, 2.0]), head)
    assert b["outside_share"] == pytest.approx(a["outside_share"], abs=0.01)
    assert b["outside_p90_mm"] == pytest.approx(a["outside_p90_mm"], rel=0.02)
