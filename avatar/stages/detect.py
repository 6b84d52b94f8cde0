"""People and faces in a photo, from MediaPipe's offline models (mediapipe 0.10.21).

Only the models bundled with mediapipe 0.10.21 are used: pose (``model_complexity=1``, with
segmentation), full-range face detection and the 478-landmark face mesh. Nothing is downloaded.

MediaPipe's pose model tracks one person per call; several people are found by running it
once on the whole photo and once on a crop around each detected face that the first person
does not explain.

Coordinates are image pixels (see :mod:`avatar.geometry.frames`): u right, v down, origin at the
top-left corner of the photo as loaded by :func:`avatar.stages.io.load_image`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import types
from dataclasses import dataclass, field

import cv2
import numpy as np

from avatar.config import DetectConfig
from avatar.errors import DependencyError, NoPersonError, PersonIndexError

log = logging.getLogger(__name__)

#: MediaPipe's 33 pose landmark names, in order.
POSE_LANDMARKS = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
)
_TORSO = (11, 12, 23, 24)
TILE_FACE_SCORE = 0.8  #: minimum score of a face found only in a tile
#: Face-mesh landmark standing in for each face landmark of the pose model (pose index ->
#: face-mesh index), for a person seen only by the face detectors (a close-up).
FACE_MESH_FOR_POSE = {0: 1, 1: 362, 2: 473, 3: 263, 4: 133, 5: 468, 6: 33, 7: 454, 8: 234,
                      9: 291, 10: 61}


#: The pose landmark each landmark becomes in a mirror image (left <-> right).
MIRROR = np.arange(len(POSE_LANDMARKS))
for _left, _right in ((1, 4), (2, 5), (3, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16),
                      (17, 18), (19, 20), (21, 22), (23, 24), (25, 26), (27, 28), (29, 30),
                      (31, 32)):
    MIRROR[_left], MIRROR[_right] = _right, _left
#: Face-mesh landmarks at the centres of the person's left and right eyes (iris centres).
FACE_MESH_EYES = (473, 468)

def mirrored_landmarks(keypoints: np.ndarray, visibility: np.ndarray, world: np.ndarray,
                       width) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose landmarks as the mirror image of the photo would give them (left <-> right).

    Args:
        keypoints: (..., 33, 2) pixels; visibility: (..., 33); world: (..., 33, 3) world
            landmarks, metres; width: the photo's width in pixels, a number or (...,).

    Returns:
        (keypoints with u -> width - u, visibility, world landmarks with x -> -x), each with
        its landmarks renumbered by :data:`MIRROR`; new arrays.
    """
    kp = np.asarray(keypoints)[..., MIRROR, :].copy()
    kp[..., 0] = np.asarray(width)[..., None] - kp[..., 0]
    w = np.asarray(world)[..., MIRROR, :].copy()
    w[..., 0] *= -1
    return kp, np.asarray(visibility)[..., MIRROR], w


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class Face:
    """A detected face.

    Attributes:
        box: (4,) float32 pixels (u0, v0, u1, v1).
        score: detector confidence in [0, 1]; 0 for a face found by the face mesh alone (a
            close-up the face detector missed).
        landmarks: (478, 3) float32 face-mesh landmarks (u, v in pixels; z in pixels relative
            to the face centre, smaller is nearer), or None when the mesh was not found.
    """

    box: np.ndarray
    score: float
    landmarks: np.ndarray | None = None

    @property
    def height(self) -> float:
        return float(self.box[3] - self.box[1])


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class Person:
    """A detected person.

    Attributes:
        keypoints: (33, 2) float32 pixels, MediaPipe pose landmarks (see :data:`POSE_LANDMARKS`).
        visibility: (33,) float32 in [0, 1]; 0 for landmarks outside the photo.
        mask: (H, W) bool, the person's silhouette.
        box: (4,) float32 pixels (u0, v0, u1, v1) of the mask and visible keypoints.
        prominence: box area (pixels) times mean torso visibility; people are sorted by it.
        face: the face assigned to this person, or None.
        source: "pose" (found by the pose model) or "face" (a close-up the pose model missed:
            the face keypoints come from the face mesh, the mask from selfie segmentation).
        world_landmarks: (33, 3) float32 metres, the pose model's 3D landmarks (its
            ``pose_world_landmarks``, learned from real people): origin between the hips, in the
            toolkit's world axes (x to the photo's right, y up, z towards the camera), or None
            (a person found through the face only).
    """

    keypoints: np.ndarray
    visibility: np.ndarray
    mask: np.ndarray
    box: np.ndarray
    prominence: float
    face: Face | None = None
    source: str = "pose"
    world_landmarks: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Detections:
    """Everything the detectors found in one photo.

    Attributes:
        persons: sorted by prominence, most prominent first.
        faces: every detected face, assigned or not.
        image_size: (H, W) pixels.
        mask_source: "alpha" when the photo's alpha channel gave the mask, else "segmentation".
        seconds: wall time per detector.
    """

    persons: tuple[Person, ...]
    faces: tuple[Face, ...]
    image_size: tuple[int, int]
    mask_source: str
    seconds: dict = field(default_factory=dict)

    def select(self, index: int | None) -> Person:
        """The person to reconstruct: ``index`` or, when None, the most prominent.

        Raises:
            NoPersonError: nobody was detected.
            PersonIndexError: ``index`` is out of range.
        """
        if not self.persons:
            raise NoPersonError("no person was detected in the photo: use a photo in which one "
                                "person's head and shoulders at least are visible")
        if index is None:
            return self.persons[0]
        if not 0 <= index < len(self.persons):
            raise PersonIndexError(f"--person {index} was asked for but {len(self.persons)} "
                                   f"person(s) were detected: choose 0..{len(self.persons) - 1}")
        return self.persons[index]


@contextlib.contextmanager
def native_stderr_silenced():
    """Silence what native libraries (TFLite, absl) write to file descriptor 2.

    MediaPipe's graphs log start-up notices straight to the C-level stderr, around Python's
    logging. They are hidden unless this module's logger is at DEBUG level; Python-level
    errors and exceptions are unaffected.
    """
    if log.isEnabledFor(logging.DEBUG):
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


#: mediapipe modules its ``solutions`` package imports and the toolkit never uses: its drawing
#: helpers, which import matplotlib.pyplot (~1 s of a build's start-up on 2 cores), and the
#: solutions it does not run (objectron, holistic and hands: 0.11 -> 0.09 s of the import).
UNUSED_MEDIAPIPE_MODULES = ("drawing_utils", "drawing_styles", "objectron", "holistic", "hands")
#: ... and packages ``import mediapipe`` runs and the toolkit never uses (paths inside the
#: package): the Tasks API with its audio, text and GenAI modules (importing mediapipe: 0.33 ->
#: 0.23 s on 2 cores); nothing in ``solutions`` imports it.
UNUSED_MEDIAPIPE_PACKAGES = ("tasks/python",)


class _DeferredModule(types.ModuleType):
    """A module whose code runs at the first access to one of its (non-dunder) attributes.

    The import system reads only dunders (``__spec__``, ``__path__``) of a module found in
    ``sys.modules``, so importing it does not run it; using it does, exactly once.
    """

    def __getattr__(self, attr: str):  # called only for attributes not yet defined
        if attr.startswith("__"):
            raise AttributeError(attr)
        spec = self.__spec__
        self.__class__ = types.ModuleType
        spec.loader.exec_module(self)
        return getattr(self, attr)


def _defer_unused_mediapipe_modules() -> dict:
    """Register :data:`UNUSED_MEDIAPIPE_MODULES` and :data:`UNUSED_MEDIAPIPE_PACKAGES` as
    deferred modules before mediapipe loads.

    Each runs (and imports what it imports: matplotlib, the Tasks API) at the first use of one
    of its attributes (:class:`_DeferredModule`), so code that draws with
    ``mediapipe.solutions.drawing_utils`` or calls ``mediapipe.tasks`` works as before. Returns
    {short name: module} of the ``solutions`` modules; empty when mediapipe is already imported
    or not installed (nothing is changed then).
    """
    import importlib.util
    from pathlib import Path

    if "mediapipe" in sys.modules:
        return {}
    spec = importlib.util.find_spec("mediapipe")  # a top-level package: nothing is imported
    if spec is None or not spec.submodule_search_locations:
        return {}
    root = Path(list(spec.submodule_search_locations)[0])
    deferred = {}
    wanted = [(f"mediapipe.python.solutions.{short}", root / "python" / "solutions" / f"{short}.py",
               short) for short in UNUSED_MEDIAPIPE_MODULES]
    wanted += [("mediapipe." + rel.replace("/", "."), root / rel / "__init__.py", None)
               for rel in UNUSED_MEDIAPIPE_PACKAGES]
    for name, path, short in wanted:
        if not path.is_file() or name in sys.modules:
            continue
        package = short is None
        module_spec = importlib.util.spec_from_file_location(
            name, path, submodule_search_locations=[str(path.parent)] if package else None)
        module = _DeferredModule(name)
        module.__spec__, module.__loader__ = module_spec, module_spec.loader
        module.__file__, module.__package__ = str(path), name if package else module_spec.parent
        if package:  # its submodules still import, without running the package's own code
            module.__path__ = [str(path.parent)]
            # ``import mediapipe.tasks.python as tasks`` finds the module in sys.modules and
            # imports no parent, then reads it as the parent's attribute: the parent package
            # (mediapipe/tasks, a docstring) is made here and given it.
            parent_name, _, child = name.rpartition(".")
            parent_path = path.parent.parent / "__init__.py"
            if parent_name not in sys.modules and parent_path.is_file():
                parent_spec = importlib.util.spec_from_file_location(
                    parent_name, parent_path, submodule_search_locations=[str(parent_path.parent)])
                parent = importlib.util.module_from_spec(parent_spec)
                parent_spec.loader.exec_module(parent)
                sys.modules[parent_name] = parent
            if parent_name in sys.modules:
                setattr(sys.modules[parent_name], child, module)
        sys.modules[name] = module
        if short is not None:
            deferred[short] = module
    return deferred


def _import_mediapipe():
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    try:
        deferred = _defer_unused_mediapipe_modules()
        import mediapipe as mp
        solutions = mp.solutions
        for short, module in deferred.items():  # as the import would have bound them
            setattr(solutions, short, module)
    except (ImportError, AttributeError) as exc:
        raise DependencyError(
            f"mediapipe 0.10.21 with its bundled models is needed ({exc}): run `make setup`, or "
            "`pip install --no-deps mediapipe==0.10.21` (later releases ship no models)") from exc
    return solutions


def _settle(*solutions) -> None:
    """Wait until each MediaPipe solution's graph has opened its calculators.

    A solution starts its graph's run on creation and the calculators open on the graph's own
    threads; TFLite logs its start-up notices from there, so a graph left to open after
    :func:`native_stderr_silenced` has restored the stream prints them to the user's terminal
    (now and then, by how the threads fall). ``_graph`` is the solution's
    ``CalculatorGraph`` in mediapipe 0.10.21, the release the toolkit pins.
    """
    for solution in solutions:
        solution._graph.wait_until_idle()


class Detector:
    """MediaPipe graphs, created once and reused for every photo (not thread-safe)."""

    def __init__(self, config: DetectConfig = DetectConfig()) -> None:
        solutions = _import_mediapipe()
        self.config = config
        with native_stderr_silenced():
            self._make_graphs(solutions, config)

    def _make_graphs(self, solutions, config: DetectConfig) -> None:
        self._pose = solutions.pose.Pose(
            static_image_mode=True, model_complexity=1, enable_segmentation=True,
            min_detection_confidence=config.min_pose_confidence)
        self._face_det = solutions.face_detection.FaceDetection(
            model_selection=1, min_detection_confidence=config.min_face_confidence)
        self._face_mesh = solutions.face_mesh.FaceMesh(
            static_image_mode=True, max_num_faces=1, refine_landmarks=True,
            min_detection_confidence=config.min_face_confidence)
        self._solutions = solutions
        self._selfie = None  # made on first use (close-ups only)
        _settle(self._pose, self._face_det, self._face_mesh)

    def close(self) -> None:
        for graph in (self._pose, self._face_det, self._face_mesh, self._selfie):
            if graph is not None:
                graph.close()

    def _selfie_mask(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) bool person pixels from MediaPipe's selfie segmentation (general model)."""
        if self._selfie is None:
            with native_stderr_silenced():
                self._selfie = self._solutions.selfie_segmentation.SelfieSegmentation(
                    model_selection=0)
                _settle(self._selfie)
        result = self._selfie.process(np.ascontiguousarray(rgb))
        if result.segmentation_mask is None:
            return np.zeros(rgb.shape[:2], bool)
        return result.segmentation_mask > 0.5

    def __enter__(self) -> "Detector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- single detectors -------------------------------------------------------------------
    def _pose_in(self, rgb: np.ndarray, offset=(0, 0), full_size=None):
        """Pose on ``rgb``; keypoints mapped into the full photo by ``offset`` (u, v)."""
        h, w = rgb.shape[:2]
        result = self._pose.process(np.ascontiguousarray(rgb))
        if result.pose_landmarks is None:
            return None
        lm = result.pose_landmarks.landmark
        kp = np.array([[p.x * w + offset[0], p.y * h + offset[1]] for p in lm], np.float32)
        vis = np.array([p.visibility for p in lm], np.float32)
        fh, fw = full_size or (h, w)
        mask = np.zeros((fh, fw), bool)
        if result.segmentation_mask is not None:
            mask[offset[1]:offset[1] + h, offset[0]:offset[0] + w] = result.segmentation_mask > 0.5
        inside = (kp[:, 0] >= 0) & (kp[:, 0] < fw) & (kp[:, 1] >= 0) & (kp[:, 1] < fh)
        vis = np.where(inside, vis, 0.0).astype(np.float32)
        world = None
        if result.pose_world_landmarks is not None:
            # MediaPipe: x right, y down, z smaller nearer the camera -> world x, -y, -z.
            world = np.array([[p.x, -p.y, -p.z] for p in result.pose_world_landmarks.landmark],
                             np.float32)
        return kp, vis, mask, world

    def _face_boxes(self, rgb: np.ndarray, offset=(0, 0)) -> list[tuple[np.ndarray, float]]:
        h, w = rgb.shape[:2]
        result = self._face_det.process(np.ascontiguousarray(rgb))
        boxes = []
        for det in result.detections or []:
            bb = det.location_data.relative_bounding_box
            box = np.array([bb.xmin * w, bb.ymin * h, (bb.xmin + bb.width) * w,
                            (bb.ymin + bb.height) * h], np.float32)
            box = np.clip(box, 0, [w, h, w, h]) + np.array([*offset, *offset], np.float32)
            boxes.append((box.astype(np.float32), float(det.score[0])))
        return boxes

    def _faces_in(self, rgb: np.ndarray) -> list[Face]:
        """Faces in the whole photo and, for small faces, in four overlapping tiles.

        The full-range detector sees the photo at 192 px, where a face of a few percent of a
        large photo vanishes; the tiles (60% of each side, one per corner) see it larger.
        """
        h, w = rgb.shape[:2]
        boxes = self._face_boxes(rgb)
        if max(h, w) >= 384:
            th, tw = int(0.6 * h), int(0.6 * w)
            for v0 in (0, h - th):
                for u0 in (0, w - tw):
                    # Tiles see hands and patterns large too: ask more of their detections.
                    boxes += [(box, score) for box, score in
                              self._face_boxes(rgb[v0:v0 + th, u0:u0 + tw], offset=(u0, v0))
                              if score >= TILE_FACE_SCORE]
        faces = []
        for box, score in sorted(boxes, key=lambda b: -b[1]):
            if box[2] - box[0] < 4 or box[3] - box[1] < 4:
                continue
            if any(_box_iou(box, f.box) > 0.3 for f in faces):
                continue  # the same face, seen again in a tile
            faces.append(Face(box=box, score=score, landmarks=self._face_mesh_in(rgb, box)))
            if len(faces) == self.config.max_people:
                break
        if not faces:
            whole = self._face_mesh_whole(rgb)
            if whole is not None:
                faces.append(whole)
        return faces

    def _face_mesh_whole(self, rgb: np.ndarray) -> Face | None:
        """The face mesh on the whole photo (its own short-range detector finds close-ups the
        full-range one misses); the face's box is its landmarks' eyes-to-mouth extent."""
        h, w = rgb.shape[:2]
        side = self.config.face_mesh_crop
        scale = side / max(h, w)
        small = cv2.resize(rgb, (max(1, round(w * scale)), max(1, round(h * scale))),
                           interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        result = self._face_mesh.process(np.ascontiguousarray(small))
        if not result.multi_face_landmarks:
            return None
        sh, sw = small.shape[:2]
        pts = np.array([[p.x * sw, p.y * sh, p.z * sw] for p in
                        result.multi_face_landmarks[0].landmark], np.float32) / scale
        # A box like the detector's: the face oval's width, brows to chin.
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        box = np.clip(np.array([lo[0], lo[1] + 0.2 * (hi[1] - lo[1]), hi[0], hi[1]], np.float32),
                      0, [w, h, w, h])
        return Face(box=box.astype(np.float32), score=0.0, landmarks=pts)

    def _face_mesh_in(self, rgb: np.ndarray, box: np.ndarray) -> np.ndarray | None:
        """478 landmarks of the face in ``box``, from a square crop twice the box's size."""
        h, w = rgb.shape[:2]
        cu, cv = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        half = 1.0 * max(box[2] - box[0], box[3] - box[1])
        side = self.config.face_mesh_crop
        scale = side / (2 * half)
        # Affine crop (pads with black outside the photo, so faces at the border still work).
        m = np.array([[scale, 0, side / 2 - scale * cu], [0, scale, side / 2 - scale * cv]])
        crop = cv2.warpAffine(rgb, m, (side, side), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
        result = self._face_mesh.process(crop)
        if not result.multi_face_landmarks:
            return None
        pts = np.array([[p.x * side, p.y * side, p.z * side]
                        for p in result.multi_face_landmarks[0].landmark], np.float32)
        pts[:, 0] = (pts[:, 0] - m[0, 2]) / scale
        pts[:, 1] = (pts[:, 1] - m[1, 2]) / scale
        pts[:, 2] /= scale
        del h, w
        return pts

    # -- the whole photo -----------------------------------------------------------------------
    def detect(self, rgb: np.ndarray, alpha: np.ndarray | None = None) -> Detections:
        """Detect people and faces.

        Args:
            rgb: (H, W, 3) uint8 photo.
            alpha: optional (H, W) uint8 alpha; when given it is the person mask, and the photo
                is composited over a neutral backdrop before detection.

        Returns:
            :class:`Detections`; ``persons`` may be empty (callers raise :class:`NoPersonError`
            through :meth:`Detections.select`).
        """
        with native_stderr_silenced():
            return self._detect(rgb, alpha)

    def _detect(self, rgb: np.ndarray, alpha: np.ndarray | None) -> Detections:
        h, w = rgb.shape[:2]
        seconds = {}
        if alpha is not None:
            rgb = composite_on_backdrop(rgb, alpha)
        t = time.perf_counter()
        faces = self._faces_in(rgb)
        seconds["faces"] = time.perf_counter() - t
        t = time.perf_counter()
        found = []
        first = self._pose_in(rgb)
        if first is not None:
            found.append(first)
        # Faces not explained by a found person: look for their person in a crop.
        for face in faces:
            if any(_face_explained(face, kp, vis) for kp, vis, _, _ in found):
                continue
            fw, fh = face.box[2] - face.box[0], face.box[3] - face.box[1]
            u0 = int(max(0, face.box[0] - 2.5 * fw))
            u1 = int(min(w, face.box[2] + 2.5 * fw))
            v0 = int(max(0, face.box[1] - 1.0 * fh))
            v1 = h
            if u1 - u0 < 32 or v1 - v0 < 32:
                continue
            more = self._pose_in(rgb[v0:v1, u0:u1], offset=(u0, v0), full_size=(h, w))
            if more is not None and _face_explained(face, more[0], more[1]) \
                    and _new_person(more, found, self.config.keypoint_visibility):
                found.append(more)
        seconds["pose"] = time.perf_counter() - t
        mask_source = "segmentation"
        persons = []
        for kp, vis, mask, world in found:
            if alpha is not None and len(found) == 1:
                mask, mask_source = alpha >= 128, "alpha"
            persons.append(_make_person(kp, vis, mask, faces, self.config.keypoint_visibility,
                                        world))
        if not found and any(f.landmarks is not None for f in faces):
            # A close-up: the pose model needs shoulders in view; the face mesh does not.
            t = time.perf_counter()
            if alpha is not None:
                mask, mask_source = alpha >= 128, "alpha"
            else:
                mask = self._selfie_mask(rgb)
            for face in faces:
                if face.landmarks is not None:
                    persons.append(face_person(face, mask, (h, w)))
            seconds["selfie"] = time.perf_counter() - t
        persons.sort(key=lambda p: -p.prominence)
        return Detections(persons=tuple(persons), faces=tuple(faces), image_size=(h, w),
                          mask_source=mask_source, seconds=seconds)


def composite_on_backdrop(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Composite ``rgb`` over a neutral grey vertical gradient using ``alpha``.

    Detectors trained on photos find people far more reliably on a photo-like backdrop than on
    black. rgb: (H, W, 3) uint8; alpha: (H, W) uint8. Returns (H, W, 3) uint8.
    """
    h, w = alpha.shape
    ramp = np.linspace(150, 110, h, dtype=np.float32)[:, None, None]
    backdrop = np.broadcast_to(ramp, (h, w, 3))
    a = alpha.astype(np.float32)[..., None] / 255.0
    return np.clip(rgb * a + backdrop * (1 - a), 0, 255).astype(np.uint8)


def _new_person(candidate, found, min_vis: float) -> bool:
    """Whether a person found in a face crop is someone else: shoulders seen, and a silhouette
    mostly outside the people already found."""
    kp, vis, mask, _ = candidate
    if vis[11] < min_vis or vis[12] < min_vis:
        return False
    area = mask.sum()
    if area == 0:
        return True
    return all((mask & other).sum() < 0.5 * area for _, _, other, _ in found)


def _box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (u0, v0, u1, v1) boxes."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _face_explained(face: Face, kp: np.ndarray, vis: np.ndarray) -> bool:
    """Whether a person's nose or eyes lie in (a margin around) the face box."""
    fw, fh = face.box[2] - face.box[0], face.box[3] - face.box[1]
    box = face.box + np.array([-0.3 * fw, -0.3 * fh, 0.3 * fw, 0.3 * fh])
    pts = kp[[0, 2, 5]]
    inside = (pts[:, 0] >= box[0]) & (pts[:, 0] <= box[2]) & (pts[:, 1] >= box[1]) & (pts[:, 1] <= box[3])
    return bool(inside.any())


def face_person(face: Face, mask: np.ndarray, size: tuple[int, int]) -> Person:
    """A person seen only through its face: the pose's face keypoints from the face mesh, the
    mask's connected part that holds the face (or the face box when segmentation missed it)."""
    import cv2

    h, w = size
    kp = np.zeros((len(POSE_LANDMARKS), 2), np.float32)
    vis = np.zeros(len(POSE_LANDMARKS), np.float32)
    for pose_i, mesh_i in FACE_MESH_FOR_POSE.items():
        kp[pose_i] = face.landmarks[mesh_i, :2]
    inside = (kp[:, 0] >= 0) & (kp[:, 0] < w) & (kp[:, 1] >= 0) & (kp[:, 1] < h)
    vis[list(FACE_MESH_FOR_POSE)] = 1.0
    vis = np.where(inside, vis, 0.0).astype(np.float32)
    cu, cv = np.clip(face.landmarks[1, :2], 0, [w - 1, h - 1]).astype(int)
    own = np.zeros((h, w), bool)
    if mask.any():
        _, labels = cv2.connectedComponents(mask.astype(np.uint8))
        if labels[cv, cu] > 0:
            own = labels == labels[cv, cu]
    if not own.any():
        u0, v0, u1, v1 = np.round(face.box).astype(int)
        own[max(v0, 0):max(v1, 0), max(u0, 0):max(u1, 0)] = True
    rows, cols = np.nonzero(own.any(axis=1))[0], np.nonzero(own.any(axis=0))[0]
    box = np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], np.float32)
    area = float((box[2] - box[0]) * (box[3] - box[1]))
    return Person(keypoints=kp, visibility=vis, mask=own, box=box, prominence=0.1 * area,
                  face=face, source="face")


#: Face-mesh landmarks at the outer corners of the person's right and left eyes.
FACE_MESH_EYE_CORNERS = (33, 263)
#: A face whose eye line turns less than this from the image plane (degrees) faces the camera.
FRONTAL_FACE_DEGREES = 50.0
#: ... when the face detector is at least this sure of it: the face mesh fits a face to a head
#: seen from behind and aside as well (a synthetic view from behind, the head turned: eye line
#: 18 degrees, detector 0.64; the person facing the camera it was made for: 32 degrees, 0.85)
FRONTAL_FACE_SCORE = 0.8


def face_yaw_degrees(face: Face | None) -> float | None:
    """How far the face mesh's eye line (right eye's outer corner to the left's) turns out of
    the image plane, degrees in [0, 180]: near 0 for a face looking at the camera, 90 in
    profile; None without a face mesh. The mesh's z is in pixels, like u and v."""
    if face is None or face.landmarks is None:
        return None
    right, left = np.asarray(face.landmarks, np.float64)[list(FACE_MESH_EYE_CORNERS)]
    across = left - right
    if not np.isfinite(across).all() or not across.any():
        return None
    return float(np.degrees(np.arctan2(abs(across[2]), across[0])))


def torso_turned_away(kp: np.ndarray, vis: np.ndarray, min_vis: float) -> bool:
    """Whether the pose landmarks show a torso seen from the back, clearly: both the left
    shoulder and the left hip on the image's left of their right twins, the shoulders apart by
    more than a third of the torso's length (not a profile)."""
    if min(vis[i] for i in (11, 12, 23, 24)) < min_vis:
        return False
    ls, rs, lh, rh = kp[11], kp[12], kp[23], kp[24]
    torso = float(np.linalg.norm((ls + rs) / 2 - (lh + rh) / 2))
    return bool(ls[0] < rs[0] and lh[0] < rh[0] and rs[0] - ls[0] > torso / 3)


def left_right_swapped(kp: np.ndarray, vis: np.ndarray, face: Face | None, min_vis: float
                        ) -> bool:
    """Whether the pose model took a person facing the camera for one seen from the back (or
    the other way round). The face mesh only finds faces that face the camera and never
    confuses the eyes; so the pose model's sides are swapped where

    * its eye landmarks lie on the face mesh's eyes, but each on the other one, or
    * the face detector is sure of the face (:data:`FRONTAL_FACE_SCORE`) and the face mesh
      sees it from the front (its eye line within :data:`FRONTAL_FACE_DEGREES` of the image
      plane) while the pose landmarks show the torso clearly from the back: no neck turns the
      head that far (where the pose model's eyes fall together, the first test cannot tell).
    """
    if face is None or face.landmarks is None:
        return False
    if min(vis[2], vis[5]) >= min_vis:
        mesh_left, mesh_right = face.landmarks[list(FACE_MESH_EYES), :2]
        pose_left, pose_right = kp[2], kp[5]
        kept = np.linalg.norm(pose_left - mesh_left) + np.linalg.norm(pose_right - mesh_right)
        swapped = np.linalg.norm(pose_left - mesh_right) + np.linalg.norm(pose_right - mesh_left)
        if swapped < 0.5 * kept:
            return True
    if face.score < FRONTAL_FACE_SCORE:
        return False
    yaw = face_yaw_degrees(face)
    return yaw is not None and yaw < FRONTAL_FACE_DEGREES and torso_turned_away(kp, vis, min_vis)


def sides_swapped(kp: np.ndarray, vis: np.ndarray, world: np.ndarray | None):
    """The pose landmarks of a person whose sides the pose model swapped: each landmark takes
    its twin's place (:data:`MIRROR`), and the world landmarks are mirrored in depth too (the
    model put the face behind the head: its 3D is the person seen from the other side). The
    photo's pixels do not move. Returns new (keypoints, visibility, world or None)."""
    w = None
    if world is not None:
        w = np.asarray(world)[MIRROR].copy()
        w[:, 2] *= -1
    return np.asarray(kp)[MIRROR].copy(), np.asarray(vis)[MIRROR].copy(), w


def _make_person(kp, vis, mask, faces, min_vis, world=None) -> Person:
    h, w = mask.shape
    seen = vis >= min_vis
    us, vs = [kp[seen, 0]], [kp[seen, 1]]
    if mask.any():
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        us += [cols[[0, -1]].astype(np.float32)]
        vs += [rows[[0, -1]].astype(np.float32)]
    us, vs = np.concatenate(us), np.concatenate(vs)
    if len(us) == 0:
        us, vs = kp[:, 0], kp[:, 1]
    box = np.clip(np.array([us.min(), vs.min(), us.max(), vs.max()], np.float32), 0, [w, h, w, h])
    area = float(max(box[2] - box[0], 1) * max(box[3] - box[1], 1))
    prominence = area * float(np.mean(vis[list(_TORSO)]) + 0.1)
    face = next((f for f in faces if _face_explained(f, kp, vis)), None)
    if left_right_swapped(kp, vis, face, min_vis):
        kp, vis, world = sides_swapped(kp, vis, world)
    return Person(keypoints=kp, visibility=vis, mask=mask, box=box.astype(np.float32),
                  prominence=prominence, face=face, world_landmarks=world)
