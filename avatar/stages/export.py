"""Writing the avatar: GLB (glTF 2.0 with skin, joints, weights and texture), OBJ, PLY.

Every file is metres, +Y up (glTF convention). Files are written to a temporary name in the
target folder and renamed into place, so an interrupted run never leaves a half file.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

import numpy as np

from avatar.errors import OutputExistsError, OutputNotWritableError
from avatar.geometry.mesh import vertex_normals
from avatar.records import AvatarMesh

FORMATS = ("glb", "obj", "ply")


@contextlib.contextmanager
def atomic_path(target: Path, force: bool):
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success.

    Raises:
        OutputExistsError: ``target`` exists and ``force`` is False.
        OutputNotWritableError: the folder cannot be written.
    """
    target = Path(target)
    if target.exists() and not force:
        raise OutputExistsError(f"{target} already exists: pass --force to overwrite it, or "
                                "choose another output folder with -o")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    except OSError as exc:
        raise OutputNotWritableError(f"cannot write in {target.parent} ({exc.strerror}): "
                                     "choose a writable output folder with -o") from exc
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual mode
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes_atomic(target: Path, data: bytes, force: bool) -> Path:
    """Write ``data`` to ``target`` atomically (see :func:`atomic_path`)."""
    with atomic_path(target, force) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def _encode_image(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _rotation_to_quaternion(m: np.ndarray) -> list[float]:
    """3x3 rotation -> unit quaternion (x, y, z, w), glTF order: of the nearest rotation
    (SVD), from its largest of 1 + trace and 1 + 2 m_ii - trace (exact for half turns too)."""
    u, _, vt = np.linalg.svd(np.asarray(m, np.float64))
    r = u @ vt
    if np.linalg.det(r) < 0:  # a reflection's nearest rotation
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    tr = np.trace(r)
    k = int(np.argmax([r[0, 0], r[1, 1], r[2, 2], tr]))
    if k == 3:
        w = np.sqrt(max(1.0 + tr, 0.0)) / 2
        q = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
             (r[1, 0] - r[0, 1]) / (4 * w), w]
    else:
        i, j, kk = k, (k + 1) % 3, (k + 2) % 3
        q = [0.0, 0.0, 0.0, 0.0]
        q[i] = np.sqrt(max(1.0 + r[i, i] - r[j, j] - r[kk, kk], 0.0)) / 2
        q[j] = (r[j, i] + r[i, j]) / (4 * q[i])
        q[kk] = (r[kk, i] + r[i, kk]) / (4 * q[i])
        q[3] = (r[kk, j] - r[j, kk]) / (4 * q[i])
    q = np.asarray(q, np.float64)
    q /= np.linalg.norm(q)
    return (q if q[3] >= 0 else -q).tolist()


#: glTF 2.0 enumerations (the specification's numeric codes).
_FLOAT, _UNSIGNED_SHORT, _UNSIGNED_INT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES, _LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 4, 9729, 9987, 33071


def pack_glb(document: dict, blob: bytes) -> bytes:
    """A binary glTF file: the 12-byte header, the JSON chunk (padded with spaces) and the
    binary chunk (padded with zeros), each to 4 bytes, as glTF 2.0's GLB container asks."""
    import json
    import struct

    text = json.dumps(document, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    blob = blob + b"\x00" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join((struct.pack("<4sII", b"glTF", 2, total),
                     struct.pack("<I4s", len(text), b"JSON"), text,
                     struct.pack("<I4s", len(blob), b"BIN\x00"), blob))


def glb_bytes(mesh: AvatarMesh, name: str = "avatar", jpeg_quality: int = 92) -> bytes:
    """Encode the avatar as a binary glTF 2.0 file with one skinned, textured mesh.

    The joints are nodes in the skeleton's hierarchy, placed in the bind pose; the inverse
    bind matrices are the inverses of their world transforms, so the file shows the avatar as
    fitted and re-posing a joint moves the mesh. The document is written as plain JSON
    (:func:`pack_glb`), glTF's own numeric codes; the face's morph targets are sparse.
    """
    source, uv, faces = mesh.split_by_uv()
    positions = mesh.vertices[source].astype(np.float32)
    normals = vertex_normals(mesh.vertices, mesh.faces)[source]
    joints = mesh.joints[source].astype(np.uint16)
    weights = mesh.weights[source].astype(np.float32)
    indices = faces.astype(np.uint32).ravel()
    ibm = np.linalg.inv(mesh.skeleton.transforms).astype(np.float32)
    ibm_cols = np.ascontiguousarray(ibm.transpose(0, 2, 1))  # glTF matrices are column-major
    image = _encode_image(mesh.texture, jpeg_quality)

    blobs, views, accessors = [], [], []

    def add_view(data: bytes, target=None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\x00" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    def add_accessor(array: np.ndarray, ctype: int, atype: str, target=None, bounds=False) -> int:
        view = add_view(np.ascontiguousarray(array).tobytes(), target)
        acc = {"bufferView": view, "byteOffset": 0, "componentType": ctype,
               "count": len(array), "type": atype}
        if bounds:
            acc["min"] = array.min(axis=0).tolist()
            acc["max"] = array.max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add_accessor(positions, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)
    a_nrm = add_accessor(normals, _FLOAT, "VEC3", _ARRAY_BUFFER)
    a_uv = add_accessor(uv.astype(np.float32), _FLOAT, "VEC2", _ARRAY_BUFFER)
    a_jnt = add_accessor(joints, _UNSIGNED_SHORT, "VEC4", _ARRAY_BUFFER)
    a_wgt = add_accessor(weights, _FLOAT, "VEC4", _ARRAY_BUFFER)
    a_idx = add_accessor(indices, _UNSIGNED_INT, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    a_ibm = add_accessor(ibm_cols.reshape(-1, 16), _FLOAT, "MAT4")
    targets = []
    for delta in ([] if mesh.morph_deltas is None else mesh.morph_deltas):
        # Sparse: only the moved vertices are stored (the face's, of the whole body); no
        # bufferView: the base is zeros (and glTF forbids a byteOffset then).
        d = np.asarray(delta, np.float32)[source]
        moved = np.flatnonzero(np.abs(d).max(axis=1) > 0).astype(np.uint32)
        if len(moved) == 0:
            moved = np.zeros(1, np.uint32)
        v_i = add_view(moved.tobytes())
        v_v = add_view(np.ascontiguousarray(d[moved]).tobytes())
        accessors.append({"componentType": _FLOAT, "count": len(positions), "type": "VEC3",
                          "min": np.minimum(d.min(axis=0), 0).tolist(),
                          "max": np.maximum(d.max(axis=0), 0).tolist(),
                          "sparse": {"count": len(moved),
                                     "indices": {"bufferView": v_i,
                                                 "componentType": _UNSIGNED_INT},
                                     "values": {"bufferView": v_v}}})
        targets.append({"POSITION": len(accessors) - 1})
    v_img = add_view(image)

    n_joints = len(mesh.skeleton.names)
    local = mesh.skeleton.local_transforms()
    nodes = []
    for j, jname in enumerate(mesh.skeleton.names):
        node = {"name": jname, "translation": local[j, :3, 3].tolist(),
                "rotation": _rotation_to_quaternion(local[j, :3, :3])}
        children = np.flatnonzero(mesh.skeleton.parents == j).tolist()
        if children:
            node["children"] = children
        nodes.append(node)
    roots = np.flatnonzero(mesh.skeleton.parents < 0).tolist()
    nodes.append({"name": name, "mesh": 0, "skin": 0})
    primitive = {"attributes": {"POSITION": a_pos, "NORMAL": a_nrm, "TEXCOORD_0": a_uv,
                                "JOINTS_0": a_jnt, "WEIGHTS_0": a_wgt},
                 "indices": a_idx, "material": 0, "mode": _TRIANGLES}
    gltf_mesh = {"name": name, "primitives": [primitive]}
    if targets:
        primitive["targets"] = targets
        gltf_mesh["weights"] = [0.0] * len(targets)
        gltf_mesh["extras"] = {"targetNames": list(mesh.morph_names)}
    blob = b"".join(blobs)
    document = {
        "asset": {"version": "2.0", "generator": "avatar"},
        "scene": 0,
        "scenes": [{"nodes": roots + [n_joints]}],
        "nodes": nodes,
        "meshes": [gltf_mesh],
        "skins": [{"name": "skeleton", "joints": list(range(n_joints)), "skeleton": roots[0],
                   "inverseBindMatrices": a_ibm}],
        "materials": [{"name": "skin", "doubleSided": False, "pbrMetallicRoughness": {
            "baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0}}],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                      "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}],
        "images": [{"bufferView": v_img, "mimeType": "image/jpeg", "name": "texture"}],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    return pack_glb(document, blob)


def _trimesh(mesh: AvatarMesh):
    import trimesh
    from PIL import Image

    source, uv, faces = mesh.split_by_uv()
    visual = trimesh.visual.TextureVisuals(
        uv=np.stack((uv[:, 0], 1.0 - uv[:, 1]), axis=1),  # trimesh UVs are v-up
        image=Image.fromarray(mesh.texture))
    return trimesh.Trimesh(mesh.vertices[source], faces, visual=visual, process=False)


def avatar_files(mesh: AvatarMesh, name: str, formats=("glb",), jpeg_quality: int = 92
                 ) -> dict[str, bytes]:
    """Encode the avatar in the given formats, in memory.

    OBJ comes with its material and texture (``name.obj``, ``name.mtl``, ``name.png``); PLY
    carries colours per vertex sampled from the texture.

    Returns:
        file name -> content.

    Raises:
        ValueError: an unknown format.
    """
    unknown = set(formats) - set(FORMATS)
    if unknown:
        raise ValueError(f"unknown format(s) {sorted(unknown)}: choose from {', '.join(FORMATS)}")
    files: dict[str, bytes] = {}
    if "glb" in formats:
        files[f"{name}.glb"] = glb_bytes(mesh, name, jpeg_quality)
    if "obj" in formats:
        from trimesh.exchange.obj import export_obj

        text, extra = export_obj(_trimesh(mesh), include_texture=True, return_texture=True,
                                 mtl_name=f"{name}.mtl")
        images = [k for k in extra if not k.endswith(".mtl")]
        mtl = extra[f"{name}.mtl"].decode()
        for i, image_name in enumerate(images):  # name the texture after the avatar
            new = f"{name}.png" if i == 0 else f"{name}_{i}.png"
            mtl = mtl.replace(image_name, new)
            files[new] = extra[image_name]
        files[f"{name}.mtl"] = mtl.encode()
        files[f"{name}.obj"] = text.encode()
    if "ply" in formats:
        tm = _trimesh(mesh)
        tm.visual = tm.visual.to_color()
        files[f"{name}.ply"] = tm.export(file_type="ply")
    return files


def write_files(out_dir: Path, files: dict[str, bytes], force: bool = False) -> dict[str, Path]:
    """Write named files into ``out_dir`` atomically, all or none when they already exist.

    Names may contain one folder level (``name_renders/front.png``).

    Raises:
        OutputExistsError: a file exists and ``force`` is False (nothing is written).
        OutputNotWritableError: the folder cannot be created or written.
    """
    out_dir = Path(out_dir)
    if not force:
        for rel in files:
            if (out_dir / rel).exists():
                raise OutputExistsError(f"{out_dir / rel} already exists: pass --force to "
                                        "overwrite it, or choose another output folder with -o")
    written = {}
    for rel, data in files.items():
        target = out_dir / rel
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputNotWritableError(f"cannot create {target.parent} ({exc.strerror}): "
                                         "choose a writable output folder with -o") from exc
        written[rel] = write_bytes_atomic(target, data, force=True)
    # A folder of the outputs (the renders) holds this build's files only: a rebuild with
    # fewer renders must not leave an earlier build's beside them.
    for folder in {Path(rel).parent for rel in files if Path(rel).parent != Path(".")}:
        keep = {Path(rel).name for rel in files if Path(rel).parent == folder}
        for stale in (out_dir / folder).iterdir():
            if stale.is_file() and stale.name not in keep and not stale.name.endswith(".part"):
                stale.unlink()
    return written


def write_avatar(mesh: AvatarMesh, out_dir: Path, name: str, formats=("glb",), force=False,
                 jpeg_quality: int = 92) -> dict[str, Path]:
    """Write the avatar in the given formats (see :func:`avatar_files`); returns format -> path.

    Raises:
        OutputExistsError, OutputNotWritableError: see :func:`write_files`.
        ValueError: an unknown format.
    """
    files = avatar_files(mesh, name, formats, jpeg_quality)
    paths = write_files(out_dir, files, force)
    return {fmt: paths[f"{name}.{fmt}"] for fmt in formats}


def _quaternion_to_rotation(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_skinned_glb(path: str | os.PathLike) -> dict:
    """Read back the skinned mesh of a GLB written by :func:`glb_bytes` (for checks).

    Returns:
        dict with ``positions`` (N, 3), ``indices`` (F, 3), ``joints`` (N, 4), ``weights``
        (N, 4), ``inverse_bind`` (J, 4, 4) row-major, ``local`` (J, 4, 4) joint-to-parent
        transforms from the nodes' TRS, ``parents`` (J,) (-1 for roots), ``names`` (J,).
    """
    import pygltflib as g

    gltf = g.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    dtypes = {g.FLOAT: np.float32, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_INT: np.uint32,
              g.UNSIGNED_BYTE: np.uint8}
    widths = {g.SCALAR: 1, g.VEC2: 2, g.VEC3: 3, g.VEC4: 4, g.MAT4: 16}

    def read(index: int) -> np.ndarray:
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        count = acc.count * widths[acc.type]
        data = np.frombuffer(blob, dtype=dtypes[acc.componentType], count=count, offset=start)
        return data.reshape(acc.count, widths[acc.type])

    def read_sparse(index: int) -> np.ndarray:
        acc = gltf.accessors[index]
        out = np.zeros((acc.count, widths[acc.type]), np.float32)
        sp = acc.sparse
        iv, vv = gltf.bufferViews[sp.indices.bufferView], gltf.bufferViews[sp.values.bufferView]
        idx = np.frombuffer(blob, dtype=dtypes[sp.indices.componentType], count=sp.count,
                            offset=iv.byteOffset or 0)
        val = np.frombuffer(blob, dtype=np.float32, count=sp.count * widths[acc.type],
                            offset=vv.byteOffset or 0).reshape(sp.count, -1)
        out[idx] = val
        return out

    prim = gltf.meshes[0].primitives[0]
    skin_ = gltf.skins[0]
    joints = skin_.joints
    node_to_joint = {n: j for j, n in enumerate(joints)}
    parents = np.full(len(joints), -1, np.int64)
    for n, node in enumerate(gltf.nodes):
        for child in node.children or []:
            if child in node_to_joint and n in node_to_joint:
                parents[node_to_joint[child]] = node_to_joint[n]
    local = np.tile(np.eye(4), (len(joints), 1, 1))
    for j, n in enumerate(joints):
        node = gltf.nodes[n]
        local[j, :3, :3] = _quaternion_to_rotation(node.rotation or [0, 0, 0, 1])
        local[j, :3, 3] = node.translation or [0, 0, 0]
    return {
        "positions": read(prim.attributes.POSITION).astype(np.float64),
        "indices": read(prim.indices).reshape(-1, 3).astype(np.int64),
        "joints": read(prim.attributes.JOINTS_0).astype(np.int64),
        "weights": read(prim.attributes.WEIGHTS_0).astype(np.float64),
        "inverse_bind": read(skin_.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1),
        "local": local, "parents": parents,
        "names": [gltf.nodes[n].name for n in joints],
        "morph_names": list((gltf.meshes[0].extras or {}).get("targetNames", [])),
        "morph_deltas": np.stack([read_sparse(t["POSITION"] if isinstance(t, dict) else t.POSITION)
                                 for t in prim.targets])
        if prim.targets else np.zeros((0, 0, 3), np.float32),
    }


def world_transforms(local: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Compose (J, 4, 4) joint-to-parent transforms into joint-to-world (parents before children
    is not required)."""
    world = np.empty_like(local)
    done = np.zeros(len(local), bool)
    while not done.all():
        for j in np.flatnonzero(~done):
            p = parents[j]
            if p < 0:
                world[j], done[j] = local[j], True
            elif done[p]:
                world[j], done[j] = world[p] @ local[j], True
    return world
