"""``avatar build``: the stages wired together, in the order the scene plan runs them.

Each stage is a function of :mod:`avatar.stages` taking and returning typed, frozen records
(:class:`~avatar.stages.io.Photo`, :class:`~avatar.stages.detect.Person`,
:class:`~avatar.stages.plan.ScenePlan`, :class:`~avatar.fitting.body.BodyFit`,
:class:`~avatar.stages.face.FaceStage`, :class:`~avatar.records.Surface`,
:class:`~avatar.records.AvatarMesh`, :class:`~avatar.stages.verify.Verification`); this module
only wires them, times them and writes the report. The plan alone decides what runs.

Everything is computed in memory first and written at the end (each file atomically), so a
photo that fails at any stage leaves no output file behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import os
import platform
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from typing import TYPE_CHECKING

from avatar.config import BuildConfig, DetectConfig, PRESETS
from avatar.errors import OutputExistsError, OutputNotWritableError
from avatar.records import AvatarMesh, Surface
from avatar.system import peak_rss_mb

if TYPE_CHECKING:  # the stages import torch, MediaPipe and the models: only when a build runs
    from avatar.fitting.body import BodyFit
    from avatar.stages.face import FaceStage
    from avatar.stages.plan import ScenePlan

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
        plan: the :class:`~avatar.stages.plan.ScenePlan` the build followed.
        surface: the :class:`~avatar.records.Surface` the texture was baked on (world frame).
        rgb: (H, W, 3) uint8, the processed photo the texture was baked from.
    """

    mesh: AvatarMesh
    report: dict
    renders: dict
    outputs: dict
    files: dict
    fit: "BodyFit | None" = None
    mask: np.ndarray | None = None
    face: "FaceStage | None" = None
    plan: "ScenePlan | None" = None
    surface: Surface | None = None
    rgb: np.ndarray | None = None


def safe_name(stem: str) -> str:
    """A file-name-safe version of a photo's stem (letters, digits, ``-``, ``_``, ``.``)."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "avatar"
    return name[:100]


@functools.lru_cache(maxsize=1)
def _import_renderer_in_background() -> None:
    """Import pyrender (~0.6 s) on a thread while detection and the fit keep the cores busy in
    native code; the OpenGL context itself is made later, on the thread that renders."""
    import threading

    from avatar.render import pyrender_module

    def target():
        try:
            pyrender_module()
        except Exception:  # noqa: BLE001 - the render stage reports the error itself
            pyrender_module.cache_clear()

    threading.Thread(target=target, name="avatar-import-pyrender", daemon=True).start()


@functools.lru_cache(maxsize=2)
def get_detector(config: DetectConfig):
    """A detector per process and config (MediaPipe graphs are loaded once)."""
    from avatar.stages.detect import Detector

    return Detector(config)


def output_names(name: str, formats, html: bool = False) -> list[str]:
    """The files a build writes into its output folder (renders excepted), by name."""
    names = [f"{name}.{fmt}" for fmt in formats] + [f"{name}.report.json"]
    if "obj" in formats:
        names += [f"{name}.mtl", f"{name}.png"]
    if html and "glb" in formats:
        names.append(f"{name}.html")
    return names


def _check_output(out_dir: Path, name: str, config: BuildConfig, force: bool,
                  source: Path | None) -> None:
    """Fail before any work when the outputs could not be written (nothing is created here)."""
    targets = [out_dir / n for n in output_names(name, config.export.formats, config.export.html)]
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


def _normal_network(body_network: str) -> dict:
    """The report's entry for the normal network a body network reads (none: empty)."""
    from avatar.registry import registry

    name = registry().get(body_network, {}).get("config", {}).get("normal_maps")
    return {"normal_network": name, "normal_network_sha256": _network_sha(name)} if name else {}


def _network_sha(name: str) -> dict:
    from avatar.registry import registry

    files = registry().get(name, {}).get("files", {})
    return {role: item["sha256"] for role, item in files.items() if role != "torch"}


def _fit_networks(fit, config) -> dict:
    """The report's networks of the fit: for the limb directions and the phenotype start, the
    network's registry name and checksums, or None where that cue came from none."""
    from avatar.body.lift import lift_available

    def entry(name):
        return None if name is None else {"name": name, "sha256": _network_sha(name)}

    lift = config.lift_network
    return {"limb_lift": entry(lift if "world_landmarks" in fit.cues and lift is not None
                               and lift_available(lift) else None),
            "body_shape": entry(config.shape_network if "phenotypes" in fit.cues else None)}


class _StageClock:
    """Wall time per stage, in the order they ran; ``progress(stage, seconds)`` after each."""

    def __init__(self, progress: Progress | None):
        self.started = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.progress = progress

    @contextlib.contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        yield
        self.timings[stage] = time.perf_counter() - t0
        if self.progress is not None:
            self.progress(stage, self.timings[stage])

    def record(self, stage: str, seconds: float) -> None:
        """A stage timed elsewhere (one that ran on a thread beside another, :class:`_Beside`)."""
        self.timings[stage] = seconds
        if self.progress is not None:
            self.progress(stage, seconds)

    def total(self) -> float:
        return time.perf_counter() - self.started


class _Beside:
    """A stage run on a thread beside the next one.

    The skin stage (NumPy, one core) and the texture stage (OpenCV and NumPy, a core and a
    fraction) do not read each other's results; on two cores they overlap for most of the
    shorter one (ryota: 0.97 s one after the other, 0.62-0.76 s beside each other). Their
    own wall times overlap in the report's ``timings_s``; ``total`` is the build's.
    """

    def __init__(self, fn, *args, name: str):
        import threading

        self.seconds = 0.0
        self._result = self._error = None
        self._thread = threading.Thread(target=self._run, args=(fn, args), daemon=True,
                                        name=f"avatar-{name}")
        self._thread.start()

    def _run(self, fn, args) -> None:
        start = time.perf_counter()
        try:
            self._result = fn(*args)
        except BaseException as error:  # noqa: BLE001 - raised again on the caller's thread
            self._error = error
        self.seconds = time.perf_counter() - start

    def wait(self) -> None:
        """Wait for the thread, without its result (the caller is raising another error)."""
        self._thread.join()

    def result(self):
        """The stage's return value, once it is done; its exception, raised here."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._result


def _warm_networks(plan, config: BuildConfig) -> None:
    """Load the ONNX networks the plan runs and run each once on zeros (:meth:`~avatar.
    stages.bodynet.OnnxBodyNetwork.warm`): onnxruntime's session set-up and first-run memory
    planning, ~0.3-0.4 s of a fresh process's body network and face stages, on a thread beside
    the body fit, whose steps leave the second core idle. The stages then find them loaded
    (their loaders are cached); their outputs do not change."""
    if plan.runs("body_network"):
        from avatar.stages.bodynet import load_body_network

        load_body_network(config.body_network.network, config.body_network.threads).warm()
    if plan.runs("face"):
        from avatar.stages.face import regressor_available

        if regressor_available(config.face):
            from avatar.face.regressor import load_face_regressor

            load_face_regressor(config.face.regressor).warm()


def _load_body_model():
    """The body model's arrays (:class:`~avatar.body.arrays.BodyArrays`, numpy: no torch),
    loaded on the caller's thread from their cache file (~0.1 s; made from anny once when
    missing, which imports torch and anny, and about a minute more while anny makes its own
    one-time cache). Returns (model, the report's ``body_model`` entry: whether this build
    loaded it, the seconds that took, imports included, and whether it made the cache)."""
    start = time.perf_counter()
    from avatar.body.arrays import load_body_arrays

    loaded = load_body_arrays.cache_info().currsize == 0
    model = load_body_arrays()
    entry = {"loaded": loaded, "seconds": round(time.perf_counter() - start, 4),
             "made_cache": bool(loaded and model.made_cache)}
    # The fit's first nearest-neighbour query would import scipy.spatial (~0.5 s) on the
    # build's thread; here it overlaps with detection's native inference.
    import scipy.spatial  # noqa: F401
    return model, entry


_PRELOAD: list = []  # the body-model future of preload_body_model, taken by the next build


def preload_body_model() -> None:
    """Start loading the body model's arrays on a thread now, for the next :func:`build` of
    this process to take: a command-line build calls it first thing, so that the load overlaps
    the rest of the start-up as well as detection. Calling it again while a load is pending
    does nothing."""
    if _PRELOAD:
        return
    import threading
    from concurrent.futures import Future

    future: Future = Future()

    def target():
        try:
            future.set_result(_load_body_model())
        except BaseException as exc:  # noqa: BLE001 - handed to the build, which raises it
            future.set_exception(exc)

    _PRELOAD.append(future)
    threading.Thread(target=target, name="avatar-body-model", daemon=True).start()


def _detect(photo, config: BuildConfig):
    """Detections of the photo, while the body model loads on a thread (started here, or
    earlier by :func:`preload_body_model`). Returns (detections, body model, the report's
    ``body_model`` entry).

    The arrays load on that thread (file reads, without the GIL) while the detectors run."""
    preload_body_model()
    body_model = _PRELOAD.pop()
    detections = get_detector(config.detect).detect(photo.rgb, photo.alpha)
    return (detections, *body_model.result())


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
    from avatar.body.rig import Skeleton
    from avatar.stages.io import load_photo
    from avatar.stages.plan import fit_config, plan_build
    from avatar.stages.texture import textured_mesh
    from avatar.stages.verify import verify

    clock = _StageClock(progress)
    if config.render.enabled and config.render.level == "all":
        _import_renderer_in_background()
    is_path = not isinstance(source, np.ndarray)
    name = safe_name(name or (Path(source).stem if is_path else "avatar"))
    if out_dir is not None:
        _check_output(Path(out_dir), name, config, force, Path(source) if is_path else None)

    with clock("load"):
        photo = load_photo(source, config.input)
    with clock("detect"):
        detections, model, body_model_load = _detect(photo, config)
        person = detections.select(config.person)
    from avatar.stages.fit import body_surface, fit_person, translate_fit  # torch: see _detect
    with clock("plan"):
        plan = plan_build(person, detections.image_size, config)
    warm = _Beside(_warm_networks, plan, config, name="warm")
    try:
        with clock("body_fit"):
            fit = fit_person(model, person, fit_config(plan, config.fit))
    finally:
        warm.wait()  # the networks are loaded once, by one thread
    warm.result()

    face = face_model = None
    if plan.runs("face"):
        from avatar.face.model import load_face_model
        from avatar.stages.face import run_face

        with clock("face"):
            face_model = load_face_model()
            face = run_face(photo.rgb, person.face.landmarks, fit.camera,
                            fit.bone_transforms[model.bone("head"), :3, 3], config.face,
                            detail=plan.runs("face_detail"))

    clothed = field = parting = None
    if plan.runs("body_network"):
        from avatar.stages.bodynet import clothed_surface, load_body_network, rigged_surface
        from avatar.stages.fuse import face_field

        with clock("body_network"):
            if face is not None:  # the network's grid takes the face's occupancy there
                field = face_field(body_surface(fit, model, naked=True), face.placed, face_model)
            network = load_body_network(config.body_network.network, config.body_network.threads)
            clothed = clothed_surface(network, photo.rgb, person.mask, fit, model.faces,
                                      config.body_network, blend=field,
                                      limb_groups=model.limb_groups)
            fit = translate_fit(fit, clothed.lift)
            face = None if face is None else face.translated(clothed.lift)
        with clock("rig"):
            surface, parting = rigged_surface(clothed.vertices, clothed.faces, fit, model,
                                              config.body_network)
    else:
        surface = body_surface(fit, model)
    hair = None
    if plan.runs("hair"):
        from avatar.stages.hair import shelled_surface

        with clock("hair"):
            surface, hair = shelled_surface(surface, fit, model, person.mask, face, face_model,
                                            config.hair.max_thickness,
                                            config.hair.max_shrink, config.hair.ear_cover)

    fusion = None
    if face is not None:
        from avatar.stages.fuse import fuse_into_body, fuse_into_network

        with clock("fuse"):
            fusion = (fuse_into_body(surface, face.placed, face_model.body_vertex)
                      if clothed is None else
                      fuse_into_network(surface, face.placed, clothed.info.voxel_m))
            surface = fusion.surface

    bust = None
    if plan.runs("bust"):
        from avatar.stages.bust import bust_plane, cut_surface

        with clock("bust"):
            surface, bust = cut_surface(surface, bust_plane(fit, model, fit.camera))

    skin = tears = None
    if plan.runs("skin"):  # beside the texture, which reads the geometry, not the weights
        from avatar.stages.skin import relax_tears

        skin = _Beside(relax_tears, surface, fit.bone_transforms[:, :3, 3], model.bone_parents,
                       config.rig, name="skin")
    try:
        with clock("texture"):
            skeleton = Skeleton(names=model.bone_labels, parents=model.bone_parents,
                                transforms=fit.bone_transforms)
            # A surface cut from the fitted body shares the body model's UVs: its layout is
            # the body model's, stored once, less the faces cut away.
            same_uv = surface.uv is model.uv or np.array_equal(surface.uv, model.uv)
            mesh, texture = textured_mesh(photo.rgb, person.mask, surface, skeleton,
                                          fit.camera, config=config.texture,
                                          base_face_uv=model.face_uv if same_uv else None)
    except BaseException:
        if skin is not None:
            skin.wait()  # no stage of this build left running behind its error
        raise
    if skin is not None:
        surface, tears = skin.result()
        clock.record("skin", skin.seconds)
        mesh = dataclasses.replace(mesh, joints=surface.joints, weights=surface.weights)
    with clock("verify"):
        check_mask = person.mask
        if bust is not None:  # a bust is checked against the person above its base
            base_v = int(np.ceil(fit.camera.project(mesh.vertices)[:, 1].max()))
            check_mask = person.mask.copy()
            check_mask[max(base_v, 0):] = False
        verification = verify(mesh, fit.camera, photo.rgb, check_mask,
                              None if face is None else face.placed, config.render,
                              None if clothed is None else clothed.info.normal_maps)

    report = _report(name, config, photo, detections, person, plan, fit, clothed, face, fusion,
                     field, texture, verification, len(skeleton.names))
    if report["body_network"] is not None:
        report["body_network"]["contacts"] = parting
    report["bust"] = None if bust is None else bust.report()
    report["hair"] = None if hair is None else hair.report()
    report["body_model"] = body_model_load
    report["skin"] = tears
    with clock("export"):
        files = encode_outputs(mesh, verification.renders, report, name, config)
    report["timings_s"] = dict(clock.timings, total=clock.total())
    report["peak_rss_mb"] = peak_rss_mb()
    files[f"{name}.report.json"] = json.dumps(report, indent=2).encode()
    if config.export.html and f"{name}.glb" in files:
        files[f"{name}.html"] = report_page(files, report, name)
    outputs = {}
    if out_dir is not None:
        from avatar.stages.export import write_files

        outputs = {k: str(v) for k, v in write_files(Path(out_dir), files, force=force).items()}
    return BuildResult(mesh=mesh, report=report, renders=verification.renders, outputs=outputs,
                       files=files, fit=fit, mask=person.mask, face=face, plan=plan,
                       surface=surface, rgb=photo.rgb)


def _report(name, config, photo, detections, person, plan, fit, clothed, face, fusion, field,
            texture, verification, joints: int) -> dict:
    """The build's ``report.json`` (all but the timings and memory, added last)."""
    image, rgb = photo.image, photo.rgb
    face_report = None
    if face is not None:
        extra = {} if field is None else {"network_field_points": field.points,
                                          "network_field_seconds": round(field.seconds, 4)}
        face_report = dict(face.report(), fusion=dict(fusion.stats, **extra))
    return {
        "avatar": {"name": name, "preset": config.preset},
        "input": {"path": str(image.path) if image.path else None, "format": image.format,
                  "mode": image.mode, "size": [image.height, image.width],
                  "processed_size": list(rgb.shape[:2]),
                  "sha256": hashlib.sha256(rgb.tobytes()).hexdigest(),
                  "alpha_mask": detections.mask_source == "alpha"},
        "detections": {
            "persons": len(detections.persons), "faces": len(detections.faces),
            "chosen_person": detections.persons.index(person), "person_requested": config.person,
            "person_boxes": [p.box.round(1).tolist() for p in detections.persons],
            "face_landmarks": person.face is not None and person.face.landmarks is not None,
            "visible_keypoints": int((person.visibility >= config.detect.keypoint_visibility).sum()),
        },
        "plan": plan.to_dict(),
        "fit": {"phenotypes": fit.phenotypes, "pose": fit.pose, "facing": fit.facing,
                "camera": {"model": "orthographic", "scale_px_per_m": fit.camera.scale,
                           "cx": fit.camera.cx, "cy": fit.camera.cy},
                "losses": fit.losses, "iterations": fit.iterations, "cues": list(fit.cues),
                "held_to_relaxed_pose": list(fit.held),
                "networks": _fit_networks(fit, config.fit),
                "seconds": {k: round(v, 4) for k, v in fit.stage_seconds.items()}},
        "body_network": None if clothed is None else dict(
            clothed.report(), network=config.body_network.network,
            sha256=_network_sha(config.body_network.network),
            **_normal_network(config.body_network.network)),
        "face": face_report,
        "texture": {"size": int(texture.image.shape[0]), "seen_fraction": texture.seen_fraction,
                    "back_fill": config.texture.back_fill,
                    "completed": {k: v["source"] for k, v in texture.regions.items()
                                  if v["source"] != "photo"},
                    "seconds": texture.seconds},
        "mesh": verification.checks,
        "skeleton": {"joints": joints, "influences": 4},
        "verify": {"silhouette_iou": verification.silhouette_iou,
                   "keypoints": fit.keypoint_error()},
        "units": "metres, +Y up, facing +Z",
        "config": config.to_dict(),
        "versions": _versions(),
    }


def report_page(files: dict[str, bytes], report: dict, name: str) -> bytes:
    """``NAME.html``: the build's offline report with its 3D viewer (:func:`avatar.viewer.report_html`)
    from the GLB, the report and the renders among ``files``."""
    from avatar.viewer import report_html

    prefix = f"{name}_renders/"
    images = {k[len(prefix):]: v for k, v in files.items() if k.startswith(prefix)}
    return report_html(files[f"{name}.glb"], report, images, title=f"{name} \u2014 avatar report"
                       ).encode()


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
    report["outputs"] = sorted(files) + [f"{name}.report.json"] + (
        [f"{name}.html"] if config.export.html and f"{name}.glb" in files else [])
    return files
