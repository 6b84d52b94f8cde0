"""Tests of avatar.eval.gltf against GLBs built with pygltflib."""

from __future__ import annotations

import numpy as np
import pygltflib as g
import pytest

from avatar.errors import AvatarError, DependencyError, MeshError
from avatar.eval.gltf import GltfReport, validate_gltf, validator_available

needs_validator = pytest.mark.skipif(
    not validator_available(),
    reason="glTF validator missing (node or tools/gltf-validator/node_modules); "
    "run `npm ci --prefix tools/gltf-validator`",
)

POSITIONS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
NORMALS = np.array([[0, 0, 1]] * 3, np.float32)
INDICES = np.array([0, 1, 2], np.uint16)


class _Builder:
    """Pack numpy arrays into one GLB buffer, one bufferView and accessor each."""

    TYPES = {1: g.SCALAR, 3: g.VEC3, 4: g.VEC4, 16: g.MAT4}
    COMPONENTS = {np.float32: g.FLOAT, np.uint16: g.UNSIGNED_SHORT}

    def __init__(self) -> None:
        self.gltf = g.GLTF2(asset=g.Asset(version="2.0", generator="avatar tests"))
        self.blob = b""

    def add(self, array, target=None, bounds=False, count=None) -> int:
        array = np.ascontiguousarray(array)
        offset, size = len(self.blob), array.nbytes
        self.gltf.bufferViews.append(
            g.BufferView(buffer=0, byteOffset=offset, byteLength=size, target=target)
        )
        self.blob += array.tobytes() + b"\0" * (-size % 4)
        flat = array.reshape(len(array), -1)
        self.gltf.accessors.append(
            g.Accessor(
                bufferView=len(self.gltf.bufferViews) - 1,
                componentType=self.COMPONENTS[array.dtype.type],
                count=count or len(array),
                type=self.TYPES[flat.shape[1]],
                min=flat.min(0).tolist() if bounds else None,
                max=flat.max(0).tolist() if bounds else None,
            )
        )
        return len(self.gltf.accessors) - 1

    def triangle(self, bounds=True, count=None, **extra) -> None:
        """Add the triangle's mesh, one material and its mesh node (node 0) in scene 0."""
        attrs = g.Attributes(
            POSITION=self.add(POSITIONS, g.ARRAY_BUFFER, bounds=bounds, count=count),
            NORMAL=self.add(NORMALS, g.ARRAY_BUFFER),
            **{k: self.add(v, g.ARRAY_BUFFER) for k, v in extra.items()},
        )
        indices = self.add(INDICES, g.ELEMENT_ARRAY_BUFFER)
        prim = g.Primitive(attributes=attrs, indices=indices, material=0)
        self.gltf.materials.append(g.Material(name="skin"))
        self.gltf.meshes.append(g.Mesh(primitives=[prim]))
        self.gltf.nodes.append(g.Node(mesh=0))
        self.gltf.scenes.append(g.Scene(nodes=[0]))
        self.gltf.scene = 0

    def save(self, path) -> str:
        self.gltf.buffers.append(g.Buffer(byteLength=len(self.blob)))
        self.gltf.set_binary_blob(self.blob)
        self.gltf.save_binary(str(path))
        return str(path)


def _codes(report: GltfReport) -> set[str]:
    return {m["code"] for m in report.messages}


@needs_validator
def test_minimal_triangle_is_valid(tmp_path):
    b = _Builder()
    b.triangle()
    report = validate_gltf(b.save(tmp_path / "tri.glb"))
    assert report.ok and report.errors == 0, report.messages
    assert report.raw["info"]["totalVertexCount"] == 3


@needs_validator
def test_skinned_triangle_is_valid(tmp_path):
    b = _Builder()
    joints = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]], np.uint16)
    weights = np.array([[0.5, 0.5, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], np.float32)
    b.triangle(JOINTS_0=joints, WEIGHTS_0=weights)
    ibm = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    ibm[1, 1, 3] = -1.0  # child joint sits at y = 1
    ibm = ibm.transpose(0, 2, 1).reshape(2, 16)  # glTF matrices are column-major
    b.gltf.nodes += [
        g.Node(name="root", children=[2]),
        g.Node(name="child", translation=[0, 1, 0]),
    ]
    b.gltf.nodes[0].skin = 0
    b.gltf.scenes[0].nodes.append(1)
    b.gltf.skins.append(g.Skin(joints=[1, 2], skeleton=1, inverseBindMatrices=b.add(ibm)))
    report = validate_gltf(b.save(tmp_path / "skinned.glb"))
    assert report.ok, report.messages
    assert report.raw["info"]["hasSkins"] is True


@needs_validator
@pytest.mark.parametrize(
    ("broken", "code"),
    [
        ({"bounds": False}, "MESH_PRIMITIVE_POSITION_ACCESSOR_WITHOUT_BOUNDS"),
        ({"count": 30}, "ACCESSOR_TOO_LONG"),
    ],
)
def test_broken_glb_reports_errors(tmp_path, broken, code):
    b = _Builder()
    b.triangle(**broken)
    report = validate_gltf(b.save(tmp_path / "broken.glb"))
    assert not report.ok and report.errors > 0
    assert code in _codes(report), report.messages


@needs_validator
def test_not_a_glb_is_a_mesh_error(tmp_path):
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"not a glb")
    with pytest.raises(MeshError, match="could not detect"):
        validate_gltf(bad)


def test_missing_file_is_an_avatar_error(tmp_path):
    with pytest.raises(AvatarError, match="not found"):
        validate_gltf(tmp_path / "nope.glb")


def test_override_to_missing_script_is_a_dependency_error(tmp_path, monkeypatch):
    glb = tmp_path / "x.glb"
    glb.write_bytes(b"glTF")
    monkeypatch.setenv("AVATAR_GLTF_VALIDATOR", str(tmp_path / "validate.mjs"))
    assert not validator_available()
    with pytest.raises(DependencyError):
        validate_gltf(glb)
