"""Tests of the synthetic clothed people (avatar.synth.people) and the dataset writer.

Fast (well under a minute on 2 cores) except the ``slow`` stress test, which runs only when
selected: ``python -m pytest tests/test_synth.py -m slow``.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from avatar.synth import people as synth
from avatar.fitting.body import FITTED_BONES
from avatar.geometry.raster import face_id_buffer
from avatar.geometry.mesh import mesh_checks
from avatar.stages.verify import silhouette_iou
from script_loader import load_script

RES = 112  # a coarser grid than the default keeps the tests fast


@pytest.fixture(scope="module")
def model():
    from avatar.body.model import load_body_model

    return load_body_model()


def _loose(spec):
    """The spec with a loose long-sleeved top and loose trousers (clearly off the body)."""
    top = dataclasses.replace(spec.top if spec.top.kind != "none" else synth.Garment("loose"),
                              kind="loose", length=0.95, hem=-0.15, offset=0.03, flare=0.03)
    bottom = synth.Garment("trousers", length=0.95, hem=0.2, offset=0.02, flare=0.02,
                           colour=(60, 90, 140))
    return dataclasses.replace(spec, top=top, bottom=bottom)


@pytest.fixture(scope="module")
def person(model):
    return synth.clothed_mesh(_loose(synth.sample_person(3)), model, resolution=RES)


def _silhouette(vertices, faces, scale=200.0, size=(400, 440)):
    """Front orthographic silhouette with a fixed camera (world origin at the image centre)."""
    w, h = size
    uv = np.stack((scale * vertices[:, 0] + w / 2, -scale * vertices[:, 1] + h / 2), axis=1)
    return face_id_buffer(uv[faces], w, h) >= 0


def _within_bounds(spec):
    for bone, rv in spec.pose:
        if bone == "root":
            continue
        limit = FITTED_BONES[bone][0]
        assert np.all(np.abs(rv) <= limit), (bone, rv, limit)


# ----------------------------------------------------------------------------------------------


def test_sample_person_is_deterministic_and_valid():
    for seed in (0, 1, 17, 123456):
        a, b = synth.sample_person(seed), synth.sample_person(seed)
        assert a == b and hash(a) == hash(b)
        assert all(0.0 <= p <= 1.0 for p in a.phenotypes) and len(a.phenotypes) == 6
        assert a.pose[0][0] == "root" and {bone for bone, _ in a.pose[1:]} == set(FITTED_BONES)
        _within_bounds(a)
        json.dumps(a.to_json())
    assert synth.sample_person(0) != synth.sample_person(1)


def test_sample_person_covers_the_variety():
    specs = [synth.sample_person(s) for s in range(300)]
    assert {s.pose_family for s in specs} == set(synth.POSE_FAMILIES)
    assert {s.top.kind for s in specs} == set(synth.TOPS)
    assert {s.bottom.kind for s in specs} == set(synth.BOTTOMS)
    assert {s.hair.kind for s in specs} == set(synth.HAIRS)
    assert {s.shoes.kind for s in specs} == set(synth.SHOE_KINDS)
    assert {s.top.pattern for s in specs if s.top.kind != "none"} == set(synth.PATTERNS)
    for s in specs:
        assert (s.top.kind == "dress") == (s.bottom.kind == "none")
    phen = np.array([s.phenotypes for s in specs])
    assert ((phen == 0.0) | (phen == 1.0)).any(axis=0).all(), "each phenotype hits an extreme"
    ages = phen[:, 1]
    assert ages.min() < 0.3 and ages.max() > 0.9, "children and the old are drawn"
    yaws = [s.pose_dict["root"] for s in specs]
    assert np.ptp(np.array(yaws)[:, 2]) > 3.0, "root yaw varies"


def test_clothed_mesh_is_deterministic(model, person):
    again = synth.clothed_mesh(person.spec, model, resolution=RES)
    assert np.array_equal(again.vertices, person.vertices)
    assert np.array_equal(again.faces, person.faces)
    assert np.array_equal(again.colors, person.colors)


def test_clothed_mesh_is_watertight_and_not_the_body(person):
    import igl

    c = mesh_checks(person.vertices, person.faces)
    assert c["finite"] and c["watertight"] and c["edge_manifold"] and c["components"] == 1
    assert c["volume_m3"] > 0 and c["degenerate_faces"] == 0
    body = mesh_checks(person.body_vertices, person.body_faces)
    assert c["volume_m3"] > 1.1 * body["volume_m3"], (c["volume_m3"], body["volume_m3"])
    d2, _, _ = igl.point_mesh_squared_distance(person.vertices.astype(np.float64),
                                               person.body_vertices.astype(np.float64),
                                               person.body_faces)
    d = np.sqrt(d2)
    assert (d > 0.01).mean() > 0.2, "a loose outfit stands > 1 cm off the body on much of it"
    assert d.max() < 0.2
    # Distinct vertex positions (files written at 0.1 um keep the surface watertight).
    rounded = np.round(person.vertices.astype(np.float64), 7)
    assert len(np.unique(rounded, axis=0)) == len(person.vertices)
    # Colours and labels per vertex.
    assert person.colors.shape == (len(person.vertices), 3) and person.colors.dtype == np.uint8
    labels = set(np.unique(person.labels).tolist())
    assert {synth.SKIN, synth.TOP, synth.BOTTOM} <= labels
    assert person.keypoints_3d.shape == (len(person.keypoint_labels), 3)


def test_garments_change_the_silhouette(model):
    base = synth.sample_person(11)
    base = dataclasses.replace(base, pose_family="standing", pose=tuple(
        (b, (0.0, 0.0, 0.0)) if b == "root" else (b, rv) for b, rv in base.pose))
    tight = dataclasses.replace(
        base, top=synth.Garment("tight", length=0.25, hem=-0.1, offset=0.006),
        bottom=synth.Garment("trousers", length=0.95, hem=0.2, offset=0.008),
        hair=synth.Garment("short", offset=0.01),
        shoes=synth.Garment("shoes", length=0.96, offset=0.01))
    dress = dataclasses.replace(
        tight, top=synth.Garment("dress", length=0.25, hem=-0.3, offset=0.008),
        bottom=synth.Garment("none", length=0.8, hem=0.2, offset=0.006, flare=0.12),
        hair=synth.Garment("long", length=0.3, offset=0.015))
    loose = _loose(tight)
    people = [synth.clothed_mesh(s, model, resolution=RES) for s in (tight, dress, loose)]
    sil = [_silhouette(p.vertices, p.faces) for p in people]
    body = _silhouette(people[0].body_vertices, people[0].body_faces)
    for s in sil:
        assert (s & body).sum() > 0.97 * body.sum(), "clothes cover the body's silhouette"
        assert s.sum() > body.sum()
    assert silhouette_iou(sil[0], sil[1]) < 0.9, "a dress and long hair change the outline"
    assert silhouette_iou(sil[0], sil[2]) < 0.95, "loose clothes change the outline"
    assert sil[1].sum() > 1.1 * sil[0].sum()
    assert synth.TOP in people[1].labels and synth.HAIR in people[1].labels


def test_occupancy_labels_agree_with_exact_winding_numbers(person):
    import igl

    pts, inside = synth.occupancy_samples(person, 600, seed=5)
    assert pts.shape == (600, 3) and pts.dtype == np.float32 and inside.dtype == bool
    again, inside2 = synth.occupancy_samples(person, 600, seed=5)
    assert np.array_equal(pts, again) and np.array_equal(inside, inside2)
    exact = igl.winding_number(person.vertices.astype(np.float64), person.faces,
                               pts.astype(np.float64)) > 0.5
    assert (exact == inside).mean() >= 0.995
    assert 0.2 < inside.mean() < 0.8, "near-surface points fall on both sides"
    # Uniform share: points spread over the bounding box, mostly outside.
    u, ui = synth.occupancy_samples((person.vertices, person.faces), 400, seed=1,
                                    uniform_fraction=1.0)
    assert ui.mean() < 0.3
    lo, hi = person.vertices.min(axis=0), person.vertices.max(axis=0)
    assert np.all(u >= lo - 0.051) and np.all(u <= hi + 0.051)


@pytest.mark.parametrize("camera", ["ortho", "persp"])
def test_render_sample(person, camera):
    s = synth.render_sample(person, seed=2, size=256, camera=camera)
    assert s.rgb.shape == (256, 256, 3) and s.rgb.dtype == np.uint8
    assert s.mask.shape == (256, 256) and s.mask.dtype == bool
    assert s.normal.shape == (256, 256, 3) and s.normal.dtype == np.uint8
    assert s.albedo.shape == (256, 256, 3) and s.albedo.dtype == np.uint8
    assert s.depth.shape == (256, 256) and s.depth.dtype == np.float32
    assert 0.05 < s.mask.mean() < 0.6
    # The mask is the mesh's projection through the returned camera.
    uv = s.camera.project(person.vertices)
    projected = face_id_buffer(uv[person.faces], 256, 256) >= 0
    assert silhouette_iou(projected, s.mask) > 0.92
    assert (s.mask & ~projected).sum() < 0.02 * s.mask.sum()
    # Normals: unit vectors inside the mask, facing the camera; background 0.
    n = s.normal[s.mask].astype(np.float64) / 127.5 - 1.0
    assert np.abs(np.linalg.norm(n, axis=1) - 1).mean() < 0.03
    towards = s.camera.view[:3, 2]
    assert (n @ towards > -0.05).mean() > 0.95
    assert not s.normal[~s.mask].any() and not s.depth[~s.mask].any()
    # Depth: metres from the camera, within the mesh's extent along the view axis.
    along = (person.vertices - s.camera.view[:3, 3]) @ -towards
    d = s.depth[s.mask]
    assert np.isfinite(d).all() and d.min() >= along.min() - 0.02 and d.max() <= along.max() + 0.02
    # Keypoints: projected ground truth, all in frame for a framed person.
    assert s.keypoints_2d.shape == (len(person.keypoint_labels), 2)
    assert s.keypoints_in_frame.all()
    np.testing.assert_allclose(s.keypoints_2d, s.camera.project(person.keypoints_3d), atol=1e-3)
    # The background is a photo-like backdrop, not black; the render is deterministic.
    assert s.rgb[~s.mask].mean() > 20 and s.rgb[~s.mask].std() > 2
    again = synth.render_sample(person, seed=2, size=256, camera=camera)
    assert np.array_equal(again.rgb, s.rgb) and np.array_equal(again.normal, s.normal)
    if camera == "ortho":
        cam = s.camera.fit_camera
        np.testing.assert_allclose(cam.project(person.keypoints_3d), s.keypoints_2d, atol=1e-3)


def test_no_nan_over_random_seeds_and_extremes(model):
    seeds = list(range(100, 117))
    specs = [synth.sample_person(s) for s in seeds]
    base = synth.sample_person(7)
    specs += [dataclasses.replace(base, phenotypes=p)
              for p in ((0.0,) * 6, (1.0,) * 6, (0.0, 1.0, 0.0, 1.0, 0.0, 1.0))]
    tpl = synth.garment_template(model)
    phen = torch.tensor([s.phenotypes for s in specs], dtype=torch.float32)
    pose = torch.cat([synth.pose_tensor(s, model) for s in specs])
    with torch.no_grad():
        out = model(phen, pose)
    assert torch.isfinite(out.vertices).all() and torch.isfinite(out.keypoints).all()
    for s in specs:
        off, label = synth.garment_fields(s, tpl, 1.0)
        assert np.isfinite(off).all() and off.min() >= 0 and off.max() < 0.15
    # The full pipeline on the extremes (a baby-like and a maximal body).
    for s in specs[-3:]:
        p = synth.clothed_mesh(s, model, resolution=96)
        c = p.checks
        assert c["finite"] and c["watertight"] and c["components"] == 1
        assert np.isfinite(p.body_vertices).all()
        r = synth.render_sample(p, s.seed, size=128)
        assert np.isfinite(r.depth).all()


def _load_make_dataset():
    return load_script("make_dataset")


def test_dataset_subject_layout(tmp_path, person):
    import trimesh
    from PIL import Image

    md = _load_make_dataset()
    assert not md.is_complete(tmp_path, "0003")
    md.write_subject(tmp_path, "0003", person)
    assert md.is_complete(tmp_path, "0003")
    scan = tmp_path / "scans" / "0003"
    mesh = trimesh.load(scan / "0003.obj", process=False)
    assert len(mesh.faces) == len(person.faces)
    # The texture gives each face its colour.
    tex = np.asarray(Image.open(scan / "material0.jpeg").convert("RGB"))
    uv = mesh.visual.uv[mesh.faces[:, 0]]
    size = tex.shape[0]
    texel = tex[((1 - uv[:, 1]) * size).astype(int), (uv[:, 0] * size).astype(int)]
    want = md.face_colours(person.faces, person.colors)
    assert np.abs(texel.astype(int) - want.astype(int)).max() <= 3
    mesh.merge_vertices(merge_tex=True)
    assert mesh.is_watertight and len(mesh.vertices) == len(person.vertices)
    body = trimesh.load(tmp_path / "fits" / "0003" / "body.obj", process=False)
    assert body.is_watertight and len(body.vertices) == len(person.body_vertices)
    param = json.loads((tmp_path / "fits" / "0003" / "anny_param.json").read_text())
    assert param["phenotypes"] == person.spec.phenotype_dict
    assert set(param["pose"]) == {"root", *FITTED_BONES}
    assert param["body_mesh"] == "body.obj"


@pytest.mark.slow
def test_stress_1000_seeds(request, model):
    expr = request.config.getoption("markexpr") or ""
    if "slow" not in expr or "not slow" in expr:
        pytest.skip("stress test: run with -m slow")
    tpl = synth.garment_template(model)
    specs = [synth.sample_person(s) for s in range(1000)]
    for s in specs:
        _within_bounds(s)
        assert all(np.isfinite(rv).all() for _, rv in s.pose)
    for start in range(0, 1000, 50):
        batch = specs[start:start + 50]
        phen = torch.tensor([s.phenotypes for s in batch], dtype=torch.float32)
        with torch.no_grad():
            out = model(phen, torch.cat([synth.pose_tensor(s, model) for s in batch]))
        assert torch.isfinite(out.vertices).all() and torch.isfinite(out.keypoints).all()
        for s in batch:
            off, _ = synth.garment_fields(s, tpl, 1.0)
            assert np.isfinite(off).all()
    for s in specs[::40]:  # 25 full meshes and renders
        p = synth.clothed_mesh(s, model)
        assert p.checks["watertight"] and p.checks["components"] == 1
        r = synth.render_sample(p, s.seed, size=256)
        assert np.isfinite(r.depth).all() and r.mask.any()
        pts, inside = synth.occupancy_samples(p, 2000, s.seed)
        assert np.isfinite(pts).all() and 0 < inside.mean() < 1
