"""Stress: the shipped body network on 200 random synthetic inputs (slow).

50 random people (every pose family, extreme phenotypes included) x 4 variants: as rendered,
tiny (1/6 of the size), truncated (the lower 40% of the photo cut away) and degraded (noisy
photo, eroded mask). Every input gives a clean surface (finite, one watertight edge-manifold
component, inside the grid) or a BodyNetworkError that says why; never NaN, a crash or an
empty mesh. Parted where body parts touch (the rig stage's first step), it stays one closed
component.
"""

from __future__ import annotations

import collections

import cv2
import numpy as np
import pytest

from avatar.body.rig import limit_tears
from avatar.geometry.mesh import mesh_checks
from avatar.geometry.topology import genus
from avatar.stages.bodynet import (BodyNetworkError, available_networks, load_body_network,
                                   parted_surface, reconstruct_body, transfer_skin_weights)
from avatar.config import BodyNetConfig
from avatar.geometry.camera import Camera
from avatar.geometry.grid import is_clean

pytestmark = pytest.mark.slow


def _variants(sample, rng):
    rgb, mask, cam = sample.rgb, sample.mask, sample.camera.fit_camera
    yield "as_rendered", rgb, mask, cam
    k = 1 / 6
    small = cv2.resize(rgb, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
    small_mask = cv2.resize(mask.astype(np.uint8), (small.shape[1], small.shape[0]),
                            interpolation=cv2.INTER_NEAREST) > 0
    yield "tiny", small, small_mask, Camera(cam.scale * k, cam.cx * k, cam.cy * k,
                                            small.shape[1], small.shape[0])
    cut = int(0.6 * rgb.shape[0])
    yield "truncated", rgb[:cut].copy(), mask[:cut].copy(), Camera(cam.scale, cam.cx, cam.cy,
                                                                    rgb.shape[1], cut)
    noisy = np.clip(rgb + rng.normal(0, 25, rgb.shape), 0, 255).astype(np.uint8)
    eroded = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    yield "degraded", noisy, eroded, cam


@pytest.mark.skipif("body_pifu" not in available_networks(), reason="no body network installed")
def test_body_network_on_200_random_inputs(body_model):
    from avatar.synth.people import clothed_mesh, render_sample, sample_person

    net = load_body_network("body_pifu", 2)
    config = BodyNetConfig(resolution=128, coarse=32, max_faces=10_000)
    outcomes = collections.Counter()
    rng = np.random.default_rng(0)
    for seed in range(50):
        spec = sample_person(20_000 + seed)
        person = clothed_mesh(spec, body_model, resolution=96, target_faces=20_000)
        sample = render_sample(person, seed, size=384)
        for name, rgb, mask, cam in _variants(sample, rng):
            if not mask.any():
                outcomes[f"{name}: empty mask"] += 1
                continue
            try:
                # clothing offsets as a fit gives them (0-4 cm), so the pull towards the
                # dressed body is exercised too
                dressed = rng.uniform(0.0, 0.04, len(person.body_vertices)).astype(np.float32)
                surf = reconstruct_body(net, rgb, mask, cam, person.body_vertices,
                                        person.body_faces, config, clothing_offsets=dressed)
            except BodyNetworkError as exc:
                assert str(exc)  # a reason, not a bare error
                outcomes[f"{name}: error"] += 1
                continue
            assert np.isfinite(surf.vertices).all()
            assert is_clean(surf.vertices, surf.faces), (seed, name)
            assert len(surf.faces) > 100
            height = np.ptp(surf.vertices[:, 1])
            assert 0.2 < height < 3.0, (seed, name, height)
            # parted where body parts touch: closed, one component, or left as it was
            pv, pf, closest, caps, parted = parted_surface(
                surf.vertices, surf.faces, person.body_vertices, person.body_faces,
                body_model.limb_groups, BodyNetConfig())
            checks = mesh_checks(pv, pf)
            assert checks["watertight"] and checks["components"] == 1, (seed, name, parted)
            # ... and a sphere: each handle the parting left cut along its shortest loop
            handles = parted["handles"]
            assert genus(pf) == handles["genus_after"], (seed, name, handles)
            assert handles["genus_after"] == 0 or "reason" in handles, (seed, name, handles)
            # every cap of the handles' cuts is kept; a contact cap a cut ran through is not
            made = parted["caps"] + handles["caps"]
            assert len(closest[0]) == len(pv) and handles["caps"] <= len(caps) <= made
            for loop, centre in caps:
                assert centre < len(pv) and (loop < len(pv)).all()
            # skinned and relaxed where a turn would tear: valid weights, fewer steep edges
            joints, weights = transfer_skin_weights(
                pv, pf, person.body_vertices, person.body_faces, body_model.skin_indices,
                body_model.skin_weights, body_model.num_bones, closest=closest)
            joints, weights, tears = limit_tears(
                pv, pf, joints, weights, person.bone_transforms[:, :3, 3],
                body_model.bone_parents)
            assert np.isfinite(weights).all() and (weights >= 0).all(), (seed, name)
            np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
            assert (joints < body_model.num_bones).all()
            assert tears["steep_edges_after"] <= tears["steep_edges_before"], (seed, name, tears)
            assert np.isfinite(tears["max_potential_after"]), (seed, name, tears)
            outcomes[f"{name}: parted"] += parted["caps"] > 0
            outcomes[f"{name}: ok"] += 1
    print(dict(outcomes))
    # Bounds on what matters, per variant of the 50 people: the photo as rendered and the
    # degraded one always give a surface; tiny and truncated photos at most rarely give a
    # typed error instead.
    ok = {name: outcomes[f"{name}: ok"] for name in ("as_rendered", "tiny", "truncated", "degraded")}
    assert ok["as_rendered"] == 50 and ok["degraded"] == 50, outcomes
    assert ok["tiny"] >= 45 and ok["truncated"] >= 45, outcomes
