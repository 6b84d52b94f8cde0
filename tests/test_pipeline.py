"""End to end: a real photo -> a valid, watertight, rigged GLB that re-poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import avatar
from avatar.config import preset
from avatar.stages.export import read_skinned_glb, world_transforms
from avatar.body.rig import skin
from avatar.eval.gltf import validate_gltf, validator_available
from avatar.geometry.mesh import mesh_checks

SAMPLE = Path(avatar.__file__).parent / "data" / "samples" / "ryota.png"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    import dataclasses

    out = tmp_path_factory.mktemp("build")
    config = preset("balanced")
    config = preset("balanced", render=dataclasses.replace(config.render, level="all"))
    result = avatar.build(SAMPLE, out, config)
    return result, out


def test_outputs_and_report(built):
    result, out = built
    assert (out / "ryota.glb").is_file()
    report = json.loads((out / "ryota.report.json").read_text())
    assert report["plan"]["framing"] == "full_body"
    assert report["mesh"]["watertight"] and report["mesh"]["components"] == 1
    assert report["mesh"]["genus"] == 0  # no tunnel through the person
    assert report["mesh"]["volume_m3"] > 0  # outward normals
    assert report["verify"]["silhouette_iou"] > 0.85
    assert report["verify"]["keypoints"]["median_px"] < 10
    stages = {s["name"]: s for s in report["plan"]["stages"]}
    assert stages["body_network"]["run"], stages["body_network"]["reason"]
    net = report["body_network"]
    assert net["network"] == "body_pifu" and set(net["sha256"]) == {"encoder", "query"}
    assert 0 < net["queries"] < net["grid_points"] / 8  # the octree skips most of the grid
    assert report["mesh"]["faces"] <= 1.2 * preset("balanced").body_network.max_faces
    for name in ("front", "side", "back", "overlay"):
        assert (out / "ryota_renders" / f"{name}.png").is_file()
    assert set(report["timings_s"]) >= {"detect", "body_fit", "texture", "verify", "total"}
    load = report["body_model"]  # loaded by this build or an earlier one in this process
    assert set(load) == {"loaded", "seconds", "made_cache"} and not load["made_cache"]
    assert report["config"]["preset"] == "balanced"
    assert not list(out.rglob("*.part"))


@pytest.mark.skipif(not validator_available(), reason="run `make setup` for the glTF validator")
def test_glb_validates(built):
    _, out = built
    report = validate_gltf(out / "ryota.glb")
    assert report.errors == 0, report.messages[:5]


def test_glb_reloads_watertight_with_valid_skin(built):
    result, out = built
    glb = read_skinned_glb(out / "ryota.glb")
    np.testing.assert_allclose(glb["weights"].sum(axis=1), 1.0, atol=1e-6)
    assert (glb["weights"] >= 0).all()
    assert glb["positions"][:, 1].min() == pytest.approx(0.0, abs=1e-4)  # feet on the ground
    assert 1.0 < np.ptp(glb["positions"][:, 1]) < 2.3  # a person's height in metres, +Y up
    # UV seams split vertices; welding them back gives the exported closed surface.
    checks = mesh_checks(result.mesh.vertices, result.mesh.faces)
    assert checks["watertight"] and checks["edge_manifold"]
    # The file shows the bind pose: joint world transforms times inverse binds are identity.
    world = world_transforms(glb["local"], glb["parents"])
    np.testing.assert_allclose(world @ glb["inverse_bind"], np.tile(np.eye(4), (len(world), 1, 1)),
                               atol=1e-4)


def test_reposing_the_skeleton_moves_the_mesh(built):
    _, out = built
    glb = read_skinned_glb(out / "ryota.glb")
    bind = world_transforms(glb["local"], glb["parents"])
    local = glb["local"].copy()
    arm = glb["names"].index("upperarm01.L")
    c, s = np.cos(1.0), np.sin(1.0)
    rot = np.eye(4)
    rot[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    local[arm] = local[arm] @ rot
    posed = world_transforms(local, glb["parents"])
    moved = skin(glb["positions"], glb["joints"], glb["weights"], bind, posed)
    shift = np.linalg.norm(moved - glb["positions"], axis=1)
    hand = glb["joints"][:, 0] == glb["names"].index("wrist.L")
    foot = glb["joints"][:, 0] == glb["names"].index("foot.R")
    assert shift[hand].min() > 0.1  # the left hand swings by tens of centimetres
    assert shift[foot].max() < 1e-6  # the right foot does not move
    same = skin(glb["positions"], glb["joints"], glb["weights"], bind, bind)
    np.testing.assert_allclose(same, glb["positions"], atol=1e-5)


def test_reposing_ryota_meets_the_goal(built):
    """Issue #12's re-pose goal on the sample (DESIGN.md section 8): turned at the shoulders,
    elbows and hips, at most 0.2% of edges stretched over 2x and none over 4x (the skin stage
    relaxes the weights where a turn would tear; before it: 0.17%, 0.04% and 12x)."""
    from avatar.eval.repose import glb_repose_stretch

    result, out = built
    worst = glb_repose_stretch(out / "ryota.glb")["worst"]
    assert worst["over_2x"] <= 0.002 and worst["over_4x"] == 0.0
    skin = result.report["skin"]
    assert skin["steep_edges_before"] > skin["steep_edges_after"] and skin["vertices_changed"] > 0
    # The skin stage runs beside the texture: the exported mesh carries the relaxed weights.
    np.testing.assert_array_equal(result.mesh.weights, result.surface.weights)
    np.testing.assert_array_equal(result.mesh.joints, result.surface.joints)
    assert result.report["timings_s"]["skin"] > 0


def test_an_error_in_the_skin_stage_reaches_the_caller(monkeypatch):
    """The skin stage's thread hands its error to the build, which raises it as it was."""
    import avatar.stages.skin

    def broken(*args, **kwargs):
        raise FloatingPointError("the skin stage failed")

    monkeypatch.setattr(avatar.stages.skin, "relax_tears", broken)
    with pytest.raises(FloatingPointError, match="the skin stage failed"):
        avatar.build(SAMPLE, None, preset("fast"))


def test_build_is_deterministic(built, tmp_path):
    result, _ = built
    again = avatar.build(SAMPLE, None, preset("balanced"))
    np.testing.assert_array_equal(again.mesh.vertices, result.mesh.vertices)
    np.testing.assert_array_equal(again.mesh.texture, result.mesh.texture)


def test_upper_body_portrait(tmp_path):
    import skimage.data

    result = avatar.build(skimage.data.astronaut(), tmp_path, preset("fast"), name="astronaut")
    report = result.report
    assert report["plan"]["framing"] == "upper_body"
    assert report["mesh"]["watertight"]
    assert report["verify"]["silhouette_iou"] > 0.8
    assert (tmp_path / "astronaut.glb").is_file()
    stages = {s["name"]: s for s in report["plan"]["stages"]}
    assert not stages["body_network"]["run"] and "whole-body" in stages["body_network"]["reason"]
    # A bust: head, neck and shoulders down to the photo's lower edge, closed, one piece.
    assert stages["bust"]["run"] and "--framing full" in stages["bust"]["reason"]
    assert report["bust"]["loops_closed"] >= 1 and report["mesh"]["components"] == 1
    # The head: the face model's skull and a hair shell; her hair is wider than the skull.
    assert stages["hair"]["run"] and "face model's skull" in stages["hair"]["reason"]
    assert report["hair"]["bins_measured"] > 0 and report["hair"]["thickness_cm"]["sides"] > 0.5
    from avatar.body.model import load_body_model

    model = load_body_model()
    mesh = result.mesh
    shoulders = np.mean([result.fit.bone_transforms[model.bone(f"upperarm01.{s}"), 1, 3]
                         for s in "LR"])
    depth = report["bust"]["depth_below_shoulders_m"]
    assert mesh.vertices[:, 1].min() > shoulders - depth - 0.02  # nothing below the cut
    # Re-posing the neck or head moves only what lies above the shoulders.
    head_bones = [model.bone(n) for n in ("neck01", "neck02", "head")]
    moved = (np.isin(mesh.joints, head_bones) & (mesh.weights > 0.01)).any(axis=1)
    assert moved.any() and mesh.vertices[moved, 1].min() > shoulders - 0.08


def test_body_network_switched_off(tmp_path):
    import dataclasses

    cfg = preset("fast")
    cfg = dataclasses.replace(cfg, body_network=dataclasses.replace(cfg.body_network, enabled=False),
                              face=dataclasses.replace(cfg.face, enabled=False),
                              render=dataclasses.replace(cfg.render, enabled=False))
    result = avatar.build(SAMPLE, None, cfg)
    stages = {s["name"]: s for s in result.report["plan"]["stages"]}
    for name in ("body_network", "face", "face_detail"):
        assert not stages[name]["run"]
        assert stages[name]["reason"] == "switched off in the configuration"
    assert stages["hair"]["run"] and "the body's skull" in stages["hair"]["reason"]
    assert result.report["body_network"] is None and result.report["face"] is None
    from avatar.body.model import load_body_model

    body = load_body_model()
    np.testing.assert_array_equal(result.mesh.faces, body.faces)  # the fitted body's own mesh
    assert result.mesh.morph_deltas is None


def test_the_face_is_fused_into_the_body(built):
    result, out = built
    face = result.report["face"]
    stages = {s["name"]: s for s in result.report["plan"]["stages"]}
    assert stages["face"]["run"], stages["face"]["reason"]
    assert face["fit"]["landmark_error_iod"] < 0.05
    assert face["fusion"]["network_field_points"] > 0  # the network's grid took the face
    checks = mesh_checks(result.mesh.vertices, result.mesh.faces)
    assert checks["watertight"] and checks["edge_manifold"] and checks["components"] == 1
    glb = read_skinned_glb(out / "ryota.glb")
    assert glb["morph_names"] == list(preset("balanced").face.morph_targets)
    jaw = glb["morph_deltas"][glb["morph_names"].index("jawOpen")]
    moved = np.abs(jaw).max(axis=1) > 0
    # Only the face moves; the chin goes down.
    assert 0 < moved.mean() < 0.3 and jaw[:, 1].min() < -0.003
    from avatar.body.model import load_body_model

    labels = load_body_model().keypoint_labels
    shoulders = result.fit.keypoints_3d[[labels.index("left_shoulder"),
                                         labels.index("right_shoulder")], 1]
    assert glb["positions"][moved, 1].min() > shoulders.max()  # above the fitted shoulders
    for name in ("face_front", "face_34", "face_profile", "face_jaw_open"):
        assert (out / "ryota_renders" / f"{name}.png").is_file()


def test_face_closeup_builds_a_head_without_the_body_network(tmp_path):
    import skimage.data

    face = skimage.data.astronaut()[20:240, 120:320]  # the face and some hair, no shoulders
    result = avatar.build(face, tmp_path, preset("fast"), name="closeup")
    report = result.report
    assert report["plan"]["framing"] == "face_closeup"
    stages = {s["name"]: s for s in report["plan"]["stages"]}
    assert not stages["body_network"]["run"]
    assert stages["face"]["run"] and stages["bust"]["run"]
    assert report["mesh"]["watertight"] and report["mesh"]["components"] == 1


def test_framing_bust_on_a_full_body_photo():
    """``--framing bust`` on ryota: no body network, a bust to the waist, one closed piece,
    its silhouette checked against the person above the bust's base."""
    import dataclasses

    cfg = preset("fast")
    cfg = dataclasses.replace(cfg, plan=dataclasses.replace(cfg.plan, framing="bust"),
                              render=dataclasses.replace(cfg.render, level="check"))
    report = avatar.build(SAMPLE, None, cfg).report
    stages = {s["name"]: s for s in report["plan"]["stages"]}
    assert stages["bust"]["run"] and stages["bust"]["reason"] == "--framing bust"
    assert not stages["body_network"]["run"]
    assert report["bust"]["depth_below_shoulders_m"] == pytest.approx(0.45)  # at most the waist
    assert report["mesh"]["watertight"] and report["mesh"]["components"] == 1
    assert report["verify"]["silhouette_iou"] > 0.85
