"""Tests of avatar.stages.export: GLB contents, re-posing as a viewer does, OBJ/PLY, atomic writes."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pygltflib as g
import pytest
import trimesh
from PIL import Image

from avatar.errors import OutputError, OutputExistsError, OutputNotWritableError
from avatar.stages.export import atomic_path, glb_bytes, write_avatar, write_bytes_atomic
from avatar.geometry.mesh import vertex_normals
from avatar.body.rig import Skeleton, skin, top_k_weights
from avatar.records import AvatarMesh
from avatar.eval.gltf import validate_gltf, validator_available

needs_validator = pytest.mark.skipif(not validator_available(),
                                     reason="glTF validator (node + gltf-validator) missing")

CHILD_Y = 0.5
EXTENTS = (1.0, 2.0, 1.0)  # the box spans y in [-1, 1]: upper corners lie above the child joint


def _rot(axis, degrees: float) -> np.ndarray:
    """4x4 rotation by ``degrees`` about ``axis`` (a 3-vector or 'x'/'y'/'z'), Rodrigues."""
    if isinstance(axis, str):
        axis = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[axis]
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)
    return m


def _trans(x, y, z) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _box_uv(vertices: np.ndarray, faces: np.ndarray):
    """A cube-map style layout: each of the 6 sides gets its own cell of a 3x2 atlas.

    The two triangles of a side share UVs, so each corner vertex is split into 3 (one per side
    it touches): 8 vertices -> 24 after split_by_uv.
    """
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                       vertices[faces[:, 2]] - vertices[faces[:, 0]])
    axis = np.abs(normals).argmax(axis=1)
    side = axis * 2 + (normals[np.arange(len(faces)), axis] > 0)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    t = (vertices - lo) / (hi - lo)
    table, uv, face_uv = {}, [], np.zeros_like(faces)
    for f, (s, face) in enumerate(zip(side, faces)):
        b, c = [k for k in range(3) if k != axis[f]]
        for corner, vtx in enumerate(face):
            key = (int(s), int(vtx))
            if key not in table:
                table[key] = len(uv)
                uv.append((((s % 3) + 0.1 + 0.8 * t[vtx, b]) / 3,
                           ((s // 3) + 0.1 + 0.8 * t[vtx, c]) / 2))
            face_uv[f, corner] = table[key]
    return np.array(uv, np.float32), face_uv.astype(np.int64)


def _make_mesh(child_local_rotation=None, texture_seed=0, root_rotation=None) -> AvatarMesh:
    box = trimesh.creation.box(extents=EXTENTS)
    vertices = np.asarray(box.vertices, np.float32)
    faces = np.asarray(box.faces, np.int64)
    uv, face_uv = _box_uv(vertices.astype(np.float64), faces)
    # at the origin, turned a little so the bind pose is not trivial
    root = _rot("y", 20.0) if root_rotation is None else root_rotation
    child_local = (_trans(0, CHILD_Y, 0) @ _rot("x", 30.0) if child_local_rotation is None
                   else _trans(0, CHILD_Y, 0) @ child_local_rotation)
    skeleton = Skeleton(names=("root", "child"), parents=np.array([-1, 0], np.int64),
                        transforms=np.stack((root, root @ child_local)))
    upper = vertices[:, 1] > 0
    raw_w = np.stack((~upper, upper), axis=1).astype(np.float64)  # (V, 2): root, child
    raw_j = np.tile(np.arange(2), (len(vertices), 1))
    joints, weights = top_k_weights(raw_j, raw_w, 4)
    texture = np.random.default_rng(texture_seed).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    return AvatarMesh(vertices=vertices, faces=faces, uv=uv, face_uv=face_uv, texture=texture,
                      skeleton=skeleton, joints=joints, weights=weights)


@pytest.fixture(scope="module")
def mesh() -> AvatarMesh:
    return _make_mesh()


@pytest.fixture(scope="module")
def glb(mesh) -> bytes:
    return glb_bytes(mesh, name="box")


# --------------------------------------------------------------------------------------------
# reading a GLB back as a viewer would


class _Reader:
    def __init__(self, data: bytes):
        self.gltf = g.GLTF2.load_from_bytes(data)
        self.blob = self.gltf.binary_blob()

    def accessor(self, index: int) -> np.ndarray:
        acc = self.gltf.accessors[index]
        view = self.gltf.bufferViews[acc.bufferView]
        dtype = {g.FLOAT: np.float32, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_INT: np.uint32,
                 g.UNSIGNED_BYTE: np.uint8}[acc.componentType]
        width = {g.SCALAR: 1, g.VEC2: 2, g.VEC3: 3, g.VEC4: 4, g.MAT4: 16}[acc.type]
        assert view.byteStride in (None, 0, width * np.dtype(dtype).itemsize)
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        n = acc.count * width
        out = np.frombuffer(self.blob, dtype=dtype, count=n, offset=start)
        return out.reshape(acc.count, width) if width > 1 else out

    def view_bytes(self, index: int) -> bytes:
        view = self.gltf.bufferViews[index]
        start = view.byteOffset or 0
        return self.blob[start:start + view.byteLength]

    def primitive(self):
        return self.gltf.meshes[0].primitives[0]

    def local_matrices(self) -> np.ndarray:
        out = []
        for node in self.gltf.nodes:
            if node.matrix is not None:
                out.append(np.array(node.matrix, np.float64).reshape(4, 4).T)  # column-major
                continue
            m = np.eye(4)
            if node.rotation is not None:
                m[:3, :3] = _quat_to_matrix(node.rotation)
            if node.scale is not None:
                m[:3, :3] = m[:3, :3] * np.asarray(node.scale)[None, :]
            if node.translation is not None:
                m[:3, 3] = node.translation
            out.append(m)
        return np.stack(out)

    def parents(self) -> np.ndarray:
        parents = np.full(len(self.gltf.nodes), -1)
        for i, node in enumerate(self.gltf.nodes):
            for c in node.children or ():
                assert parents[c] == -1, "a node has two parents"
                parents[c] = i
        return parents

    def world_matrices(self, local=None) -> np.ndarray:
        local = self.local_matrices() if local is None else local
        parents = self.parents()
        world = [None] * len(local)

        def get(i):
            if world[i] is None:
                world[i] = local[i] if parents[i] < 0 else get(parents[i]) @ local[i]
            return world[i]

        return np.stack([get(i) for i in range(len(local))])

    def inverse_bind_matrices(self) -> np.ndarray:
        flat = self.accessor(self.gltf.skins[0].inverseBindMatrices)
        return flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # column-major


def _quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = q  # glTF order
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# --------------------------------------------------------------------------------------------
# the test mesh itself


def test_split_by_uv_splits_the_seams(mesh):
    source, uv, faces = mesh.split_by_uv()
    assert len(source) == 24  # 8 corners x 3 sides each
    np.testing.assert_array_equal(np.bincount(source, minlength=8), [3] * 8)
    assert uv.shape == (24, 2) and ((uv >= 0) & (uv <= 1)).all()
    # the split faces describe the same triangles with the same UVs
    np.testing.assert_array_equal(mesh.vertices[source][faces], mesh.vertices[mesh.faces])
    np.testing.assert_array_equal(uv[faces], mesh.uv[mesh.face_uv])


def test_vertex_normals_of_box_point_outwards(mesh):
    n = vertex_normals(mesh.vertices, mesh.faces)
    assert n.dtype == np.float32 and n.shape == (8, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    assert (np.einsum("ij,ij->i", n, mesh.vertices) > 0).all()
    assert (np.sign(n) == np.sign(mesh.vertices)).all()


# --------------------------------------------------------------------------------------------
# GLB


@needs_validator
def test_glb_passes_khronos_validator(glb, tmp_path):
    path = tmp_path / "box.glb"
    path.write_bytes(glb)
    report = validate_gltf(path)
    assert report.errors == 0, report.messages
    assert report.warnings == 0, report.messages


def test_glb_attributes_are_the_split_mesh(mesh, glb):
    r = _Reader(glb)
    source, uv, faces = mesh.split_by_uv()
    prim = r.primitive()
    pos = r.accessor(prim.attributes.POSITION)
    assert pos.dtype == np.float32
    np.testing.assert_array_equal(pos, mesh.vertices[source].astype(np.float32))
    np.testing.assert_array_equal(r.accessor(prim.attributes.TEXCOORD_0), uv)
    idx = r.accessor(prim.indices).reshape(-1, 3)
    np.testing.assert_array_equal(idx, faces)
    np.testing.assert_array_equal(pos[idx], mesh.vertices[mesh.faces])  # same triangles
    nrm = r.accessor(prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
    acc = r.gltf.accessors[prim.attributes.POSITION]
    np.testing.assert_allclose(acc.min, pos.min(axis=0))
    np.testing.assert_allclose(acc.max, pos.max(axis=0))


def test_glb_skin_attributes(mesh, glb):
    r = _Reader(glb)
    prim = r.primitive()
    joints = r.accessor(prim.attributes.JOINTS_0)
    weights = r.accessor(prim.attributes.WEIGHTS_0)
    n_joints = len(r.gltf.skins[0].joints)
    assert n_joints == len(mesh.skeleton.names) == 2
    assert joints.shape == weights.shape == (24, 4)
    assert (joints < n_joints).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)
    assert (weights >= 0).all()
    source, _, _ = mesh.split_by_uv()
    upper = mesh.vertices[source, 1] > 0
    np.testing.assert_array_equal(joints[:, 0], upper.astype(np.uint16))  # child=1, root=0
    np.testing.assert_array_equal(weights[:, 0], 1.0)
    names = [r.gltf.nodes[j].name for j in r.gltf.skins[0].joints]
    assert names == ["root", "child"]


def test_glb_file_shows_the_bind_pose(mesh, glb):
    r = _Reader(glb)
    skin_joints = r.gltf.skins[0].joints
    world = r.world_matrices()[skin_joints]
    ibm = r.inverse_bind_matrices()
    np.testing.assert_allclose(ibm @ world, np.tile(np.eye(4), (len(skin_joints), 1, 1)),
                               atol=1e-5)
    # and the node hierarchy reproduces the skeleton's world transforms
    np.testing.assert_allclose(world, mesh.skeleton.transforms, atol=1e-6)
    # the mesh node sits at the scene root, so joint transforms alone place the skin
    mesh_nodes = [i for i, n in enumerate(r.gltf.nodes) if n.mesh is not None]
    assert len(mesh_nodes) == 1 and r.gltf.nodes[mesh_nodes[0]].skin == 0
    assert r.parents()[mesh_nodes[0]] == -1
    assert mesh_nodes[0] in r.gltf.scenes[r.gltf.scene].nodes


def test_glb_texture_decodes_to_8x8(mesh, glb):
    r = _Reader(glb)
    tex = r.gltf.materials[0].pbrMetallicRoughness.baseColorTexture.index
    image = r.gltf.images[r.gltf.textures[tex].source]
    data = r.view_bytes(image.bufferView)
    img = Image.open(io.BytesIO(data))
    assert img.format == "JPEG" and image.mimeType == "image/jpeg"
    assert img.size == (8, 8)
    rgb = np.asarray(img.convert("RGB"))
    assert rgb.shape == (8, 8, 3)
    # JPEG is lossy, but the mean colour survives
    np.testing.assert_allclose(rgb.mean(axis=(0, 1)), mesh.texture.mean(axis=(0, 1)), atol=12)


def test_reposing_the_reloaded_file_moves_only_the_upper_half(mesh, glb):
    """What a viewer does: turn the child node, skin with the file's weights and IBMs."""
    r = _Reader(glb)
    prim = r.primitive()
    pos = r.accessor(prim.attributes.POSITION).astype(np.float64)
    joints = r.accessor(prim.attributes.JOINTS_0).astype(np.int64)
    weights = r.accessor(prim.attributes.WEIGHTS_0).astype(np.float64)
    skin_joints = r.gltf.skins[0].joints
    ibm = r.inverse_bind_matrices()
    local = r.local_matrices()
    child = skin_joints[1]
    local[child] = local[child] @ _rot("z", 90.0)
    posed = r.world_matrices(local)[skin_joints]
    bind = np.linalg.inv(ibm)
    out = skin(pos, joints, weights, bind, posed)
    upper = pos[:, 1] > 0
    np.testing.assert_allclose(out[~upper], pos[~upper], atol=1e-5)
    moved = np.linalg.norm(out[upper] - pos[upper], axis=1)
    assert (moved > 0.1).all()
    # rigid about the child joint: distances to it are kept
    joint = bind[1, :3, 3]
    np.testing.assert_allclose(joint, [0, CHILD_Y, 0], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(out[upper] - joint, axis=1),
                               np.linalg.norm(pos[upper] - joint, axis=1), atol=1e-5)
    # analytic: the world rotation is the child's bind frame's Z axis, by 90 degrees
    frame = mesh.skeleton.transforms[1]
    expected = frame @ _rot("z", 90.0) @ np.linalg.inv(frame)
    homo = np.concatenate((pos[upper], np.ones((upper.sum(), 1))), axis=1)
    np.testing.assert_allclose(out[upper], (homo @ expected.T)[:, :3], atol=1e-5)


def test_reposing_without_change_keeps_the_mesh(glb):
    r = _Reader(glb)
    prim = r.primitive()
    pos = r.accessor(prim.attributes.POSITION).astype(np.float64)
    world = r.world_matrices()[r.gltf.skins[0].joints]
    out = skin(pos, r.accessor(prim.attributes.JOINTS_0).astype(np.int64),
               r.accessor(prim.attributes.WEIGHTS_0).astype(np.float64),
               np.linalg.inv(r.inverse_bind_matrices()), world)
    np.testing.assert_allclose(out, pos, atol=1e-5)


def test_glb_is_deterministic(mesh, glb):
    assert glb_bytes(mesh, name="box") == glb


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1)])
def test_glb_half_turn_about_a_principal_axis(axis):
    r = _Reader(glb_bytes(_make_mesh(child_local_rotation=_rot(axis, 180.0))))
    world = r.world_matrices()[r.gltf.skins[0].joints]
    np.testing.assert_allclose(r.inverse_bind_matrices() @ world,
                               np.tile(np.eye(4), (2, 1, 1)), atol=1e-5)


def test_glb_half_turn_about_diagonal_axes():
    rng = np.random.default_rng(7)
    axes = [(1, -1, 0), (0, 1, -1), (1, 0, -1), (1, -1, 1), (1, 1, 0)]
    axes += [tuple(a) for a in rng.normal(size=(20, 3))]
    wrong = []
    for axis in axes:
        # an exact half turn, as a mirrored bone frame gives: R = 2 a a^T - I
        a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
        half_turn = np.eye(4)
        half_turn[:3, :3] = 2 * np.outer(a, a) - np.eye(3)
        mesh = _make_mesh(child_local_rotation=half_turn, root_rotation=np.eye(4))
        r = _Reader(glb_bytes(mesh))
        world = r.world_matrices()[r.gltf.skins[0].joints]
        if not np.allclose(world, mesh.skeleton.transforms, atol=1e-5):
            wrong.append(axis)
    assert not wrong, f"{len(wrong)}/{len(axes)} half turns exported wrongly, e.g. {wrong[:3]}"


def test_glb_random_rotations_round_trip():
    rng = np.random.default_rng(5)
    for _ in range(20):
        axis = rng.normal(size=3)
        angle = rng.uniform(-179.0, 179.0)
        r = _Reader(glb_bytes(_make_mesh(child_local_rotation=_rot(axis, angle))))
        world = r.world_matrices()[r.gltf.skins[0].joints]
        np.testing.assert_allclose(r.inverse_bind_matrices() @ world,
                                   np.tile(np.eye(4), (2, 1, 1)), atol=1e-5)
        for node in r.gltf.nodes[:2]:
            assert np.linalg.norm(node.rotation) == pytest.approx(1.0, abs=1e-9)


# --------------------------------------------------------------------------------------------
# write_avatar


def test_write_avatar_all_formats(mesh, tmp_path):
    out = write_avatar(mesh, tmp_path, "av", formats=("glb", "obj", "ply"))
    assert set(out) == {"glb", "obj", "ply"}
    for fmt, path in out.items():
        assert path == tmp_path / f"av.{fmt}" and path.is_file() and path.stat().st_size > 0
    assert (tmp_path / "av.glb").read_bytes() == glb_bytes(mesh, "av")
    mtl = tmp_path / "av.mtl"
    assert mtl.is_file()
    obj_text = (tmp_path / "av.obj").read_text()
    assert "mtllib av.mtl" in obj_text
    maps = [line.split(None, 1)[1].strip() for line in mtl.read_text().splitlines()
            if line.startswith("map_Kd")]
    assert len(maps) == 1
    tex = tmp_path / maps[0]
    assert tex.is_file()
    assert np.asarray(Image.open(tex).convert("RGB")).shape == (8, 8, 3)
    assert not list(tmp_path.glob("*.part")) and not list(tmp_path.glob(".*"))

    n_split = len(mesh.split_by_uv()[0])
    obj = trimesh.load(tmp_path / "av.obj", process=False, force="mesh")
    assert len(obj.vertices) == n_split and len(obj.faces) == len(mesh.faces)
    np.testing.assert_allclose(np.sort(obj.vertices, axis=0),
                               np.sort(mesh.vertices[mesh.split_by_uv()[0]], axis=0), atol=1e-6)
    assert obj.visual.uv is not None and len(obj.visual.uv) == n_split
    ply = trimesh.load(tmp_path / "av.ply", process=False)
    assert len(ply.vertices) == n_split and len(ply.faces) == len(mesh.faces)
    assert ply.visual.kind == "vertex" and ply.visual.vertex_colors.shape[0] == n_split


def test_write_avatar_files_get_the_usual_mode(mesh, tmp_path):
    out = write_avatar(mesh, tmp_path, "av")
    umask = os.umask(0)
    os.umask(umask)
    assert out["glb"].stat().st_mode & 0o777 == 0o666 & ~umask


def test_obj_texture_is_named_after_the_avatar(tmp_path):
    a, b = _make_mesh(texture_seed=1), _make_mesh(texture_seed=2)
    write_avatar(a, tmp_path, "first", formats=("obj",))
    write_avatar(b, tmp_path, "second", formats=("obj",))
    assert (tmp_path / "first.png").is_file() and (tmp_path / "second.png").is_file()
    assert "map_Kd first.png" in (tmp_path / "first.mtl").read_text()
    first = trimesh.load(tmp_path / "first.obj", process=False, force="mesh")
    np.testing.assert_array_equal(np.asarray(first.visual.material.image.convert("RGB")),
                                  a.texture)


def test_write_again_without_force_keeps_the_first_file(mesh, tmp_path):
    first = write_avatar(mesh, tmp_path, "av")["glb"]
    before = first.read_bytes()
    other = _make_mesh(texture_seed=9)
    with pytest.raises(OutputExistsError, match=r"already exists.*--force") as info:
        write_avatar(other, tmp_path, "av")
    assert isinstance(info.value, OutputError) and info.value.exit_code == 5
    assert str(first) in str(info.value)
    assert first.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["av.glb"]  # no temp file left


def test_write_again_with_force_overwrites(mesh, tmp_path):
    first = write_avatar(mesh, tmp_path, "av")["glb"]
    before = first.read_bytes()
    other = _make_mesh(texture_seed=9)
    again = write_avatar(other, tmp_path, "av", force=True)["glb"]
    assert again == first
    after = first.read_bytes()
    assert after != before and after == glb_bytes(other, "av")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["av.glb"]


def test_unknown_format_raises_value_error_and_writes_nothing(mesh, tmp_path):
    with pytest.raises(ValueError, match=r"unknown format.*'fbx'.*glb, obj, ply"):
        write_avatar(mesh, tmp_path, "av", formats=("glb", "fbx"))
    assert list(tmp_path.iterdir()) == []


def test_output_folder_under_a_file_is_not_writable(mesh, tmp_path):
    (tmp_path / "file").write_bytes(b"x")
    target = tmp_path / "file" / "sub"
    with pytest.raises(OutputNotWritableError, match=r"cannot create .*file.*writable output folder") as info:
        write_avatar(mesh, target, "av")
    assert info.value.exit_code == 5
    assert (tmp_path / "file").read_bytes() == b"x"
    with pytest.raises(OutputNotWritableError):
        write_bytes_atomic(tmp_path / "file" / "x.bin", b"data", force=True)


# --------------------------------------------------------------------------------------------
# atomic_path / write_bytes_atomic


def test_atomic_path_failure_leaves_nothing(tmp_path):
    target = tmp_path / "out.glb"
    seen = []
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target, force=False) as tmp:
            seen.append(tmp)
            assert tmp.parent == tmp_path and tmp.name.endswith(".part")
            tmp.write_bytes(b"half a file")
            raise RuntimeError("boom")
    assert not target.exists()
    assert not seen[0].exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_failure_keeps_an_existing_target(tmp_path):
    target = tmp_path / "out.glb"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target, force=True) as tmp:
            tmp.write_bytes(b"new, but broken")
            raise RuntimeError("boom")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.glb"]


def test_atomic_path_success_renames_into_place(tmp_path):
    target = tmp_path / "out.bin"
    with atomic_path(target, force=False) as tmp:
        assert not target.exists()  # nothing visible until the block ends
        tmp.write_bytes(b"abc")
    assert target.read_bytes() == b"abc"
    assert list(tmp_path.iterdir()) == [target]


def test_write_bytes_atomic(tmp_path):
    target = tmp_path / "x.bin"
    assert write_bytes_atomic(target, b"one", force=False) == target
    with pytest.raises(OutputExistsError):
        write_bytes_atomic(target, b"two", force=False)
    assert target.read_bytes() == b"one"
    write_bytes_atomic(target, b"three", force=True)
    assert target.read_bytes() == b"three"
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_path_accepts_str(tmp_path):
    with atomic_path(str(tmp_path / "s.txt"), force=False) as tmp:
        Path(tmp).write_text("ok")
    assert (tmp_path / "s.txt").read_text() == "ok"
