"""The package's architecture, checked: import boundaries, one import root, no private names
used across modules, cheap imports.

The layers (``ARCHITECTURE.md``): the build's runtime (``avatar.stages``, ``avatar.pipeline``,
``avatar.batch``, ``avatar.cli``, ``avatar.viewer`` and what they stand on: ``avatar.geometry``,
``avatar.body``, ``avatar.face``, ``avatar.fitting``, ``avatar.models``) never imports the
synthetic-data generators (``avatar.synth``) or the evaluation (``avatar.eval``); the geometry
primitives import no stage. Imports inside functions count: they run when a build runs.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: installed module prefix -> folder in the repository
PACKAGES = {"avatar.models": ROOT / "models", "avatar.fitting": ROOT / "fitting",
            "avatar": ROOT / "avatar"}
RUNTIME = ("avatar.stages", "avatar.pipeline", "avatar.batch", "avatar.cli", "avatar.viewer",
           "avatar.geometry", "avatar.body", "avatar.face", "avatar.fitting", "avatar.models",
           "avatar.records", "avatar.render", "avatar.config", "avatar.registry",
           "avatar.system", "avatar.errors", "avatar.doctor")
OFFLINE_ONLY = ("avatar.synth", "avatar.eval")


def _modules() -> dict[str, Path]:
    out = {}
    for prefix, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([prefix, *parts])
            if prefix == "avatar" and parts and parts[0] in ("models", "fitting"):
                continue
            out.setdefault(name, path)
    return out


MODULES = _modules()


def _imports(path: Path) -> list[tuple[int, str, tuple[str, ...]]]:
    """(line, module, names) of every import in a file, function-level ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module, tuple(a.name for a in node.names)))
    return out


def _within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_module_list_covers_the_packages():
    assert "avatar.stages.fuse" in MODULES and "avatar.fitting.body" in MODULES
    assert "avatar.models.pifu" in MODULES and "avatar.synth.people" in MODULES
    assert len(MODULES) > 50


@pytest.mark.parametrize("name", sorted(n for n in MODULES if _within(n, RUNTIME)))
def test_runtime_never_imports_the_generators_or_the_evaluation(name):
    bad = [f"line {line}: {mod}" for line, mod, _ in _imports(MODULES[name])
           if _within(mod, OFFLINE_ONLY)]
    assert not bad, f"{name} imports offline-only code: {bad}"


@pytest.mark.parametrize("name", sorted(n for n in MODULES if _within(n, ("avatar.geometry",))))
def test_geometry_imports_no_stage(name):
    bad = [mod for _, mod, _ in _imports(MODULES[name])
           if _within(mod, ("avatar.stages", "avatar.pipeline", "avatar.body", "avatar.face",
                            "avatar.fitting"))]
    assert not bad, f"{name} imports {bad}"


def test_no_private_name_is_imported_from_another_module():
    found = []
    files = [*MODULES.values(), *(ROOT / "scripts").glob("*.py"), *(ROOT / "tests").glob("*.py")]
    for path in files:
        for line, mod, names in _imports(path):
            if not mod.startswith("avatar"):
                continue
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                found.append(f"{path.relative_to(ROOT)}:{line}: from {mod} import {private}")
    assert not found, "\n".join(found)


def test_one_import_root():
    """Scripts and tests import ``avatar.*`` only: no ``sys.path`` edits, no top-level
    ``models``/``fitting`` packages (they are installed as ``avatar.models``/``avatar.fitting``)."""
    found = []
    for path in [*(ROOT / "scripts").glob("*.py"), *(ROOT / "tests").glob("*.py")]:
        text = path.read_text()
        if path.name != "test_install.py" and path.name != Path(__file__).name \
                and "sys.path.insert" in text:
            found.append(f"{path.name}: sys.path.insert")
        for line, mod, _ in _imports(path):
            if mod.split(".")[0] in ("models", "fitting", "scripts"):
                found.append(f"{path.name}:{line}: import {mod}")
    assert not found, found


def test_importing_the_cli_and_the_pipeline_is_cheap():
    """Nothing heavy at import: torch, MediaPipe, pyrender and onnxruntime load when a stage
    that needs them runs."""
    probe = ("import sys, avatar, avatar.cli, avatar.pipeline, avatar.config; "
             "print(','.join(m for m in ('torch', 'mediapipe', 'pyrender', 'onnxruntime', "
             "'avatar.synth', 'avatar.eval') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "", f"imported at start-up: {out}"


def _after_the_detectors_import(checks: str) -> None:
    """Run ``checks`` (Python source) in a fresh interpreter, after the detector's mediapipe
    import (``solutions`` bound), and assert that it passes."""
    code = ("import sys\n"
            "from avatar.stages.detect import _import_mediapipe\n"
            "solutions = _import_mediapipe()\n" + checks)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_mediapipe_drawing_helpers_load_only_when_used():
    """The detector does not pay for matplotlib (mediapipe's drawing helpers import it), and
    code that draws with mediapipe still finds them."""
    _after_the_detectors_import(
            "assert 'matplotlib.pyplot' not in sys.modules, 'matplotlib imported'\n"
            "import mediapipe as mp\n"
            "assert mp.solutions.drawing_utils.DrawingSpec(thickness=2).thickness == 2\n"
            "assert mp.solutions.drawing_styles.get_default_pose_landmarks_style()\n")


def test_mediapipe_solutions_the_detector_does_not_run_load_only_when_used():
    """objectron, holistic and hands stay unrun after the detector's import, and work when
    used."""
    _after_the_detectors_import(
            "names = ['mediapipe.python.solutions.' + m for m in ('objectron', 'holistic', "
            "'hands')]\n"
            "run = [n for n in names if type(sys.modules[n]).__name__ != '_DeferredModule']\n"
            "assert not run, run\n"
            "import mediapipe as mp\n"
            "assert mp.solutions.holistic.Holistic and mp.solutions.objectron.Objectron\n"
            "assert mp.solutions.hands.HandLandmark.WRIST == 0\n")


def test_mediapipe_tasks_load_only_when_used():
    """``import mediapipe`` runs its Tasks API (audio, text, GenAI: 0.1 s on 2 cores) though
    the detector uses only ``solutions``: it is deferred, and code that uses it still works,
    through the attribute and through an import of one of its modules."""
    _after_the_detectors_import(
            "assert solutions.pose.Pose and solutions.face_mesh.FaceMesh\n"
            "loaded = [m for m in sys.modules if m.startswith('mediapipe.tasks.python.')]\n"
            "assert not loaded, loaded\n"
            "from mediapipe.tasks.python.vision import PoseLandmarker\n"
            "import mediapipe as mp\n"
            "assert mp.tasks.vision.PoseLandmarker is PoseLandmarker\n"
            "assert mp.tasks.BaseOptions\n")
