"""`models/` and `fitting/` install under the `avatar` namespace, editable and not."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE = ("import avatar, avatar.models, avatar.fitting.body, avatar.pipeline, avatar.viewer; "
         "from avatar.face.model import MODEL_PATH; from avatar.viewer.pages import asset_text; "
         "assert MODEL_PATH.is_file(), MODEL_PATH; "
         "assert len(asset_text('vendor/three-viewer.min.js')) > 100_000; "
         "print(avatar.__file__); print(avatar.fitting.body.__file__)")


def test_editable_install_imports_the_namespaces(tmp_path):
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=tmp_path, capture_output=True,
                         text=True, check=True).stdout.split()
    assert Path(out[1]) == ROOT / "fitting" / "body.py"


def test_wheel_installs_models_and_fitting_inside_avatar(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(tmp_path / "dist"), str(ROOT)], check=True,
                   capture_output=True)
    wheel = next((tmp_path / "dist").glob("avatar-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "avatar/fitting/body.py" in names and "avatar/models/__init__.py" in names
    assert "avatar/data/samples/ryota.png" in names
    for package in ("stages", "geometry", "body", "face", "batch", "eval", "synth", "viewer"):
        assert f"avatar/{package}/__init__.py" in names, package
    assert "avatar/viewer/assets/vendor/three-viewer.min.js" in names
    assert "avatar/models/face_model.npz" in names
    assert not any(n.startswith(("models/", "fitting/")) for n in names)  # no top-level clash
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"}
    out = subprocess.run([sys.executable, "-I", "-c",
                          f"import sys; sys.path.insert(0, {str(site)!r}); {PROBE}"],
                         cwd=tmp_path, capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split()[1] == str(site / "avatar" / "fitting" / "body.py")


def test_doctor_writes_the_toolkits_bytecode_once():
    from avatar.doctor import compile_sources

    compile_sources()
    assert compile_sources() == 0  # nothing missing or stale the second time
    for folder in (ROOT / "avatar" / "stages", ROOT / "fitting", ROOT / "models"):
        assert list((folder / "__pycache__").glob("*.pyc")), folder
