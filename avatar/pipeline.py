"""``avatar build``: the stages wired together. Each stage lives in its own module.

Everything is computed in memory first and written at the end (each file atomically), so a
photo that fails at any stage leaves no output file behind.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import platform
import re
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from avatar.config import BuildConfig, DetectConfig, PRESETS
from avatar.errors import MeshError, OutputExistsError, OutputNotWritableError
from avatar.records import AvatarMesh

log = logging.getLogger(__name__)

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class BuildResult:
    """What :func:`build` made.

    Attributes:
        mesh: the avatar (world frame, bind pose = fitted pose).
        report: the report written as ``<name>.report.json``.
        renders: name -> (H, W, 3) uint8 verification images.
        outputs: file name -> path of every file written (empty when ``out_dir`` is None).
        files: file name -> bytes of every output (what ``outputs`` holds, or would).
        fit: the :class:`~avatar.fitting.body.BodyFit` (world frame, grounded) the avatar
            was built on.
        mask: (H, W) bool, the person mask used (at the processed image's size).
        face: the :class:`~avatar.stages.face.FaceStage` (fit, placed head) or None (no face stage).
    """

    mesh: AvatarMesh
    report: dict
    renders: dict
    outputs: dict
    files: dict
    fit: object = None
    mask: np.ndarray | None = None
    face: object = None


def safe_name(stem: str) -> str:
    """A file-name-safe version of a photo's stem (letters, digits, ``-``, ``_``, ``.``)."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "avatar"
    return name[:100]


@functools.lru_cache(maxsize=1)
def _import_renderer_in_background() -> None:
    """Import pyrender (~0.6 s) on a thread while detection and the fit keep the cores busy in
    native code; the OpenGL context itself is made later, on the thread that renders."""
    import threading

    from avatar.render import _pyrender

    def target():
        try:
            _pyrender()
        except Exception:  # noqa: BLE001 - the render stage reports the error itself
            _pyrender.cache_clear()

    threading.Thread(target=target, name="avatar-import-pyrender", daemon=True).start()


@functools.lru_cache(maxsize=2)
def get_detector(config: DetectConfig):
    """A detector per process and config (MediaPipe graphs are loaded once)."""
    from avatar.stages.detect import Detector

    return Detector(config)


def output_names(name: str, formats) -> list[str]:
    """The files a build writes into its output folder (renders excepted), by name."""
    names = [f"{name}.{fmt}" for fmt in formats] + [f"{name}.report.json"]
    if "obj" in formats:
        names += [f"{name}.mtl", f"{name}.png"]
    return names


def _check_output(out_dir: Path, name: str, config: BuildConfig, force: bool,
                  source: Path | None) -> None:
    """Fail before any work when the outputs could not be written (nothing is created here)."""
    targets = [out_dir / n for n in output_names(name, config.export.formats)]
    targets.append(out_dir / f"{name}_renders")
    if source is not None and any(t.resolve() == source.resolve() for t in targets):
        raise OutputExistsError(f"writing {name} into {out_dir} would overwrite the input photo "
                                f"{source}: choose another output folder with -o or --name")
    if not force:
        existing = [str(t) for t in targets if t.exists()]
        if existing:
            raise OutputExistsError(f"{existing[0]} already exists: pass --force to overwrite, "
                                    "or choose another output folder with -o")
    ancestor = out_dir
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise OutputNotWritableError(f"cannot create the output folder {out_dir} ({ancestor} is "
                                     "not a writable folder): choose a writable folder with -o")


def _versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("avatar", "torch", "numpy", "mediapipe", "anny", "trimesh", "libigl",
                 "pyrender", "onnxruntime", "opencv-contrib-python-headless", "pygltflib"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _available_stages(config: BuildConfig) -> frozenset[str]:
    """The optional model stages installed for this config ("body_network", "face",
    "face_detail")."""
    from avatar.stages.bodynet import available_networks
    from avatar.stages.face import detail_available
    from avatar.face.model import MODEL_PATH

    out = set()
    if config.body_network.network in available_networks():
        out.add("body_network")
    if MODEL_PATH.is_file():
        out.add("face")
    if config.face.enabled and config.face.detail and detail_available(config.face):
        out.add("face_detail")
    return frozenset(out)


def _disabled_stages(config: BuildConfig) -> frozenset[str]:
    """The optional stages the configuration switches off."""
    out = set()
    if not config.body_network.enabled:
        out.add("body_network")
    if not config.face.enabled:
        out.update(("face", "face_detail"))
    if not config.face.detail:
        out.add("face_detail")
    return frozenset(out)


def _network_sha(name: str) -> dict:
    from avatar.registry import registry

    files = registry().get(name, {}).get("files", {})
    return {role: item["sha256"] for role, item in files.items() if role != "torch"}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _ground(fit, model):
    """Move the fitted body so its lowest point is at y = 0 and its pelvis above the origin."""
    pelvis = fit.bone_transforms[0, :3, 3]
    return _translate(fit, np.array([-pelvis[0], -fit.vertices[:, 1].min(), -pelvis[2]]))


def _translate(fit, offset: np.ndarray):
    """The fit moved by ``offset`` (3,) metres (vertices, bones, keypoints and camera)."""
    from dataclasses import replace

    bones = fit.bone_transforms.copy()
    bones[:, :3, 3] += offset
    naked = None if fit.body_vertices is None else (fit.body_vertices + offset).astype(np.float32)
    return replace(fit, vertices=(fit.vertices + offset).astype(np.float32), bone_transforms=bones,
                   body_vertices=naked,
                   keypoints_3d=(fit.keypoints_3d + offset).astype(np.float32),
                   camera=fit.camera.translated(offset))


def _overlay(rgb: np.ndarray, colour: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32).copy()
    out[mask] = 0.4 * out[mask] + 0.6 * colour[mask]
    edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    out[edge] = (255, 64, 32)
    return out.astype(np.uint8)


def _renders(mesh: AvatarMesh, camera, rgb, size: int):
    """Front (photo camera), side and back views, textured and shaded, plus the overlay.

    Returns (name -> (H, W, 3) uint8 image, front mask (H, W) bool at the photo's size).
    """
    from avatar.render import camera_view, get_renderer, look_from

    source, uv, faces = mesh.split_by_uv()
    verts = mesh.vertices[source]
    r = get_renderer()
    view, xmag, ymag = camera_view(camera)
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    centre = (lo + hi) / 2
    half = 0.55 * float(np.max(hi - lo))
    square = (size, size)
    (front, front_mask, _), side, back = r.render_views(
        verts, faces, [(view, xmag, ymag, (camera.width, camera.height)),
                       (look_from(centre, 90), half, half, square),
                       (look_from(centre, 180), half, half, square)],
        uv=uv, texture=mesh.texture)
    shaded_front, shaded_side = r.render_views(
        mesh.vertices, mesh.faces, [(look_from(centre, 0), half, half, square),
                                    (look_from(centre, 90), half, half, square)], flat=False)
    out = {"front": front, "overlay": _overlay(rgb, front, front_mask), "side": side[0],
           "back": back[0], "front_shaded": shaded_front[0], "side_shaded": shaded_side[0]}
    return out, front_mask


def _face_renders(mesh: AvatarMesh, placed, size: int) -> dict:
    """The fused head, textured, from the front, at 3/4 (45 degrees) and in profile (90), and
    shaded from the front with the ``jawOpen`` morph target at weight 1 (if exported)."""
    from avatar.render import get_renderer, look_from

    source, uv, faces = mesh.split_by_uv()
    lo, hi = placed.vertices.min(axis=0), placed.vertices.max(axis=0)
    centre = (lo + hi) / 2
    half = 0.6 * float(np.max(hi - lo))
    square = (size, size)
    r = get_renderer()
    views = [(look_from(centre, yaw), half, half, square) for yaw in (0, 45, 90)]
    out = {}
    for label, (img, _, _) in zip(("face_front", "face_34", "face_profile"),
                                  r.render_views(mesh.vertices[source], faces, views, uv=uv,
                                                 texture=mesh.texture)):
        out[label] = img
    if "jawOpen" in mesh.morph_names:
        opened = mesh.vertices + mesh.morph_deltas[list(mesh.morph_names).index("jawOpen")]
        pair = r.render_views(mesh.vertices, mesh.faces, views[:1], flat=False) + \
            r.render_views(opened, mesh.faces, views[:1], flat=False)
        out["face_jaw_open"] = np.concatenate([p[0] for p in pair], axis=1)
    return out


def build(source, out_dir: str | Path | None = None, config: BuildConfig = PRESETS["balanced"],
          *, name: str | None = None, force: bool = False,
          progress: Progress | None = None) -> BuildResult:
    """Build the avatar of the person in a photo.

    Args:
        source: a photo path, or an (H, W, 3) uint8 RGB array.
        out_dir: folder for ``<name>.glb`` (and other formats), ``<name>.report.json`` and
            ``<name>_renders/``; None: nothing is written.
        config: a :class:`~avatar.config.BuildConfig` (see :data:`~avatar.config.PRESETS`).
        name: output base name; default: the photo's stem, sanitised.
        force: overwrite existing outputs.
        progress: called as ``progress(stage, seconds)`` after each stage.

    Returns:
        :class:`BuildResult`.

    Raises:
        AvatarError subclasses: InputError (unusable photo), NoPersonError, FitError,
        MeshError, OutputExistsError / OutputNotWritableError, RenderError, DependencyError.
    """
    from avatar.body.model import load_body_model
    from avatar.fitting.body import fit_body
    from avatar.stages.io import load_image
    from avatar.stages.plan import plan_scene
    from avatar.body.rig import Skeleton, top_k_weights
    from avatar.stages.texture import bake_texture
    from avatar.geometry.mesh import mesh_checks
    from avatar.stages.verify import silhouette_iou

    timings: dict[str, float] = {}
    started = time.perf_counter()
    clock = [started]

    def done(stage: str) -> None:
        now = time.perf_counter()
        timings[stage] = now - clock[0]
        clock[0] = now
        if progress is not None:
            progress(stage, timings[stage])

    if config.render.enabled:
        _import_renderer_in_background()
    is_path = not isinstance(source, np.ndarray)
    name = safe_name(name or (Path(source).stem if is_path else "avatar"))
    if out_dir is not None:
        _check_output(Path(out_dir), name, config, force, Path(source) if is_path else None)

    image = load_image(source, max_pixels=config.input.max_pixels, min_side=config.input.min_side)
    rgb, alpha = image.rgb, image.alpha
    scale = min(1.0, config.input.max_side / max(image.height, image.width))
    if scale < 1.0:
        size = (round(image.width * scale), round(image.height * scale))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        alpha = None if alpha is None else cv2.resize(alpha, size, interpolation=cv2.INTER_AREA)
    if alpha is not None:
        transparent = float((alpha < 128).mean())
        if not 0.02 <= transparent <= 0.98:
            alpha = None  # a few transparent pixels are not a matte
    done("load")

    # The body model (torch, anny; ~1.5 s on a cold start) loads while MediaPipe detects.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="avatar-body-model") as loader:
        body_model = loader.submit(load_body_model)
        detections = get_detector(config.detect).detect(rgb, alpha)
        model = body_model.result()
    person_index = config.person
    person = detections.select(person_index)
    chosen = detections.persons.index(person)
    done("detect")

    plan = plan_scene(person, detections.image_size, config.plan, config.detect.keypoint_visibility,
                      available=_available_stages(config), disabled=_disabled_stages(config))
    done("plan")

    done("body_model")
    fit = _ground(fit_body(model, person.keypoints, person.visibility, person.mask, config.fit),
                  model)
    done("body_fit")

    body_face_part = model.vertex_bone[model.faces[:, 0]]
    face_stage = face_model = None
    if plan.runs("face"):
        from avatar.stages.face import run_face
        from avatar.face.model import load_face_model

        face_model = load_face_model()
        face_stage = run_face(rgb, person.face.landmarks, fit.camera,
                              fit.bone_transforms[model.bone("head"), :3, 3], config.face,
                              detail=plan.runs("face_detail"))
        done("face")
    surface = blend = None
    if plan.runs("body_network"):
        from avatar.stages.bodynet import (load_body_network, reconstruct_body,
                                    transfer_skin_weights, transfer_surface_attributes)

        if face_stage is not None:
            # The network's grid takes the face's occupancy over the face region.
            from avatar.stages.fuse import FaceField, fuse_face

            bj, bw = top_k_weights(model.skin_indices, model.skin_weights, 4)
            closed = fuse_face(fit.body_vertices, model.faces, model.uv, model.face_uv,
                               body_face_part, bj, bw, face_stage.placed,
                               head_vertex=face_model.body_vertex, levels=0)
            from avatar.face.model import EYE_CAVITY, MOUTH_CAVITY

            pockets = np.zeros(len(model.faces), bool)
            head_part = face_model.face_part[:len(face_model.body_face)]
            pockets[face_model.body_face[np.isin(head_part, (EYE_CAVITY, MOUTH_CAVITY))]] = True
            blend = FaceField(face_stage.placed, closed.vertices, closed.faces, filled=pockets)
        network = load_body_network(config.body_network.network, config.body_network.threads)
        surface = reconstruct_body(network, rgb, person.mask, fit.camera, fit.body_vertices,
                                   model.faces, config.body_network, blend=blend)
        done("body_network")
        # The clothed surface stands on the ground (shoes and hems move the lowest point).
        lift = np.array([0.0, -float(surface.vertices[:, 1].min()), 0.0])
        fit = _translate(fit, lift)
        if face_stage is not None:
            import dataclasses

            face_stage = dataclasses.replace(face_stage,
                                             placed=face_stage.placed.translated(lift))
        vertices, faces = (surface.vertices + lift).astype(np.float32), surface.faces
        joints, weights = transfer_skin_weights(vertices, faces, fit.vertices, model.faces,
                                                model.skin_indices, model.skin_weights,
                                                model.num_bones)
        uv, face_uv, face_part = transfer_surface_attributes(
            vertices, faces, fit.vertices, model.faces, model.uv, model.face_uv, body_face_part)
        done("rig")
    else:
        vertices, faces, uv, face_uv = fit.vertices, model.faces, model.uv, model.face_uv
        joints, weights = top_k_weights(model.skin_indices, model.skin_weights, 4)
        face_part = body_face_part
    fusion, morph_names, morph_deltas = None, (), None
    if face_stage is not None:
        from avatar.stages.fuse import SNAP_DISTANCE, fuse_face

        head_vertex = face_model.body_vertex if surface is None else None
        # The fitted body's mesh takes the face by vertex index; a surface of the body network
        # already follows it (FaceField). Either is refined and snapped (within a grid cell of
        # the network's surface) only to carry the detail, if any.
        detail = face_stage.detail is not None
        fusion = fuse_face(vertices, faces, uv, face_uv, face_part, joints, weights,
                           face_stage.placed, head_vertex=head_vertex,
                           levels=2 * detail,
                           snap_distance=SNAP_DISTANCE if surface is None else surface.voxel_m,
                           coarse=surface is None, snap=detail)
        vertices, faces, uv, face_uv = fusion.vertices, fusion.faces, fusion.uv, fusion.face_uv
        face_part, joints, weights = fusion.face_part, fusion.joints, fusion.weights
        morph_names, morph_deltas = fusion.morph_names, fusion.morph_deltas
        done("fuse")
    skeleton = Skeleton(names=model.bone_labels, parents=model.bone_parents,
                        transforms=fit.bone_transforms)
    texture = bake_texture(rgb, person.mask, vertices, faces, uv, face_uv, face_part, fit.camera,
                           head_part=model.bone("head"), config=config.texture)
    mesh = AvatarMesh(vertices=vertices, faces=faces, uv=texture.uv,
                      face_uv=texture.face_uv, texture=texture.image, skeleton=skeleton,
                      joints=joints, weights=weights, morph_names=morph_names,
                      morph_deltas=morph_deltas)
    done("texture")

    checks = mesh_checks(mesh.vertices, mesh.faces)
    if not (checks["finite"] and checks["watertight"] and checks["faces"] > 0):
        raise MeshError(f"the avatar mesh failed its checks ({checks}); nothing was written")
    renders, front_mask = {}, None
    if config.render.enabled:
        renders, front_mask = _renders(mesh, fit.camera, rgb, config.render.size)
        if face_stage is not None:
            renders.update(_face_renders(mesh, face_stage.placed, config.render.size))
    iou = silhouette_iou(front_mask, person.mask) if front_mask is not None else None
    done("verify")

    report = {
        "avatar": {"name": name, "preset": config.preset},
        "input": {"path": str(image.path) if image.path else None, "format": image.format,
                  "mode": image.mode, "size": [image.height, image.width],
                  "processed_size": list(rgb.shape[:2]),
                  "sha256": hashlib.sha256(rgb.tobytes()).hexdigest(),
                  "alpha_mask": detections.mask_source == "alpha"},
        "detections": {
            "persons": len(detections.persons), "faces": len(detections.faces),
            "chosen_person": chosen, "person_requested": person_index,
            "person_boxes": [p.box.round(1).tolist() for p in detections.persons],
            "face_landmarks": person.face is not None and person.face.landmarks is not None,
            "visible_keypoints": int((person.visibility >= config.detect.keypoint_visibility).sum()),
        },
        "plan": plan.to_dict(),
        "fit": {"phenotypes": fit.phenotypes, "pose": fit.pose, "facing": fit.facing,
                "camera": {"model": "orthographic", "scale_px_per_m": fit.camera.scale,
                           "cx": fit.camera.cx, "cy": fit.camera.cy},
                "losses": fit.losses, "iterations": fit.iterations},
        "body_network": None if surface is None else dict(
            surface.report(), network=config.body_network.network,
            sha256=_network_sha(config.body_network.network)),
        "face": None if face_stage is None else dict(
            face_stage.report(), fusion=dict(
                fusion.stats, **({} if blend is None else
                                 {"network_field_points": blend.points,
                                  "network_field_seconds": round(blend.seconds, 4)}))),
        "texture": {"size": int(texture.image.shape[0]), "seen_fraction": texture.seen_fraction},
        "mesh": checks,
        "skeleton": {"joints": len(skeleton.names), "influences": 4},
        "verify": {"silhouette_iou": iou, "keypoints": fit.keypoint_error()},
        "units": "metres, +Y up, facing +Z",
        "config": config.to_dict(),
        "versions": _versions(),
    }
    files = encode_outputs(mesh, renders, report, name, config)
    done("export")
    report["timings_s"] = dict(timings, total=time.perf_counter() - started)
    report["peak_rss_mb"] = _peak_rss_mb()
    files[f"{name}.report.json"] = json.dumps(report, indent=2).encode()
    outputs = {}
    if out_dir is not None:
        from avatar.stages.export import write_files

        outputs = {k: str(v) for k, v in write_files(Path(out_dir), files, force=force).items()}
    return BuildResult(mesh=mesh, report=report, renders=renders, outputs=outputs, files=files,
                       fit=fit, mask=person.mask, face=face_stage)


def encode_outputs(mesh: AvatarMesh, renders: dict, report: dict, name: str,
                   config: BuildConfig) -> dict[str, bytes]:
    """Every output file of a build but the report, in memory: file name -> bytes.

    ``report["outputs"]`` is filled with the names, relative to the output folder.
    """
    from avatar.stages.export import avatar_files

    files = avatar_files(mesh, name, config.export.formats, config.export.jpeg_quality)
    for label, img in renders.items():
        ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        files[f"{name}_renders/{label}.png"] = png.tobytes()
    report["outputs"] = sorted(files) + [f"{name}.report.json"]
    return files
