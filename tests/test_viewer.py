"""Tests of avatar.viewer: the offline HTML report, viewer and gallery pages.

Two kinds:

- Page contents (no browser): determinism, escaping, defensive reading of the report, input
  checks, no network references, the 1 MB size budget without the GLB.
- In a real browser: headless Chromium (Debian's /usr/bin/chromium, WebGL on SwiftShader)
  driven by ``tools/browser/check_page.mjs`` (playwright-core) opens each page from
  ``file://`` with every non-file/data/blob request blocked, waits for
  ``window.avatarViewer.ready`` and checks: no console or page errors, the skinned mesh with
  its bones and morph targets, that clicking "Arms up" changes the rendered pixels, that a
  morph slider changes the face; the gallery lists a failed item with its error and sorts by
  a column. These skip when chromium, node or tools/browser/node_modules is missing.

The test GLBs are made here with the toolkit's own exporter (no build): the body model's mesh
in its rest pose (the toolkit's 104-bone rig and bone names) with two face morph targets, a
Mixamo-named box figure (another rig's names), and an unskinned box (no pose controls).
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from avatar.viewer import MISSING, gallery_html, report_html, viewer_html

ROOT = Path(__file__).resolve().parents[1]
BROWSER_TOOLS = ROOT / "tools" / "browser"
CHECK_PAGE = BROWSER_TOOLS / "check_page.mjs"
CHROMIUM = os.environ.get("AVATAR_CHROMIUM", "/usr/bin/chromium")
BROWSER_TIMEOUT_S = 240


def _toolkit():
    """The exporter and its types, imported lazily (torch and the body model are slow)."""
    from avatar.body.rig import Skeleton, top_k_weights
    from avatar.records import AvatarMesh
    from avatar.stages.export import glb_bytes

    return {"glb_bytes": glb_bytes, "AvatarMesh": AvatarMesh, "Skeleton": Skeleton,
            "top_k_weights": top_k_weights}


def _texture(size: int = 128) -> np.ndarray:
    """A smooth coloured texture with a grid, so a textured render is not flat."""
    u, v = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    grid = ((np.floor(u * 16) + np.floor(v * 16)) % 2) * 25
    rgb = np.stack([150 + 80 * u + grid, 110 + 60 * v + grid, 90 + 50 * (1 - u) + grid], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


# -- test GLBs ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def toolkit_glb() -> bytes:
    """The body model in its rest pose exported like a build: 104 joints, two morph targets."""
    torch = pytest.importorskip("torch")
    from avatar.body.model import load_body_model

    t = _toolkit()
    model = load_body_model()
    out = model(torch.full((1, 6), 0.5), model.identity_pose())
    vertices = out.vertices[0].detach().numpy().astype(np.float32)
    transforms = out.bone_transforms[0].detach().numpy().astype(np.float64)
    joints, weights = t["top_k_weights"](model.skin_indices, model.skin_weights, 4)
    uv = model.uv.copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # the body model's UVs are v-up; AvatarMesh's are glTF's
    head = model.bone("head")
    head_y = transforms[head, 1, 3]
    on_head = model.vertex_bone == head
    jaw = on_head & (vertices[:, 1] < head_y + 0.06) & (vertices[:, 2] > transforms[head, 2, 3])
    deltas = np.zeros((2, len(vertices), 3), np.float32)
    deltas[0, jaw, 1] = -0.03  # jawOpen: the lower front of the head drops 3 cm
    deltas[1, on_head & (vertices[:, 1] > head_y + 0.09), 2] = 0.01  # browInnerUp-ish
    mesh = t["AvatarMesh"](
        vertices=vertices, faces=model.faces, uv=uv.astype(np.float32), face_uv=model.face_uv,
        texture=_texture(), skeleton=t["Skeleton"](names=tuple(model.bone_labels),
                                                   parents=model.bone_parents,
                                                   transforms=transforms),
        joints=joints, weights=weights, morph_names=("jawOpen", "browInnerUp"),
        morph_deltas=deltas)
    return t["glb_bytes"](mesh, "toolkit")


# A Mixamo-named figure: (name, parent, head position in metres).
MIXAMO = (
    ("mixamorig:Hips", None, (0, 1.0, 0)), ("mixamorig:Spine", 0, (0, 1.15, 0)),
    ("mixamorig:Neck", 1, (0, 1.5, 0)), ("mixamorig:Head", 2, (0, 1.6, 0)),
    ("mixamorig:LeftShoulder", 1, (0.05, 1.45, 0)), ("mixamorig:LeftArm", 4, (0.2, 1.45, 0)),
    ("mixamorig:LeftForeArm", 5, (0.45, 1.45, 0)), ("mixamorig:LeftHand", 6, (0.7, 1.45, 0)),
    ("mixamorig:RightShoulder", 1, (-0.05, 1.45, 0)), ("mixamorig:RightArm", 8, (-0.2, 1.45, 0)),
    ("mixamorig:RightForeArm", 9, (-0.45, 1.45, 0)), ("mixamorig:RightHand", 10, (-0.7, 1.45, 0)),
    ("mixamorig:LeftUpLeg", 0, (0.1, 0.95, 0)), ("mixamorig:LeftLeg", 12, (0.1, 0.5, 0)),
    ("mixamorig:LeftFoot", 13, (0.1, 0.08, 0)), ("mixamorig:RightUpLeg", 0, (-0.1, 0.95, 0)),
    ("mixamorig:RightLeg", 15, (-0.1, 0.5, 0)), ("mixamorig:RightFoot", 16, (-0.1, 0.08, 0)),
)


@pytest.fixture(scope="module")
def mixamo_glb() -> bytes:
    """A T-posed box figure with Mixamo bone names, each box skinned to one bone (no morphs)."""
    trimesh = pytest.importorskip("trimesh")
    t = _toolkit()
    heads = np.array([p for _, _, p in MIXAMO], np.float64)
    parents = np.array([-1 if p is None else p for _, p, _ in MIXAMO], np.int64)
    transforms = np.tile(np.eye(4), (len(MIXAMO), 1, 1))
    transforms[:, :3, 3] = heads
    parts, joints = [], []
    for j in range(len(MIXAMO)):
        children = np.flatnonzero(parents == j)
        if len(children):
            tail = heads[children[0]]
        else:  # a leaf: half the parent's length further on
            tail = heads[j] + (heads[j] - heads[parents[j]]) * 0.5
        centre, extent = (heads[j] + tail) / 2, np.abs(tail - heads[j])
        box = trimesh.creation.box(extents=np.maximum(extent, 0.09))
        box.apply_translation(centre)
        parts.append(box)
        joints.append(np.full(len(box.vertices), j))
    body = trimesh.util.concatenate(parts)
    vertices = np.asarray(body.vertices, np.float32)
    faces = np.asarray(body.faces, np.int64)
    uv = np.stack([(vertices[:, 0] + 0.8) / 1.6, 1 - vertices[:, 1] / 1.8], axis=1)
    idx = np.zeros((len(vertices), 4), np.uint16)
    idx[:, 0] = np.concatenate(joints)
    w = np.zeros((len(vertices), 4), np.float32)
    w[:, 0] = 1
    mesh = t["AvatarMesh"](vertices=vertices, faces=faces, uv=np.clip(uv, 0, 1).astype(np.float32),
                           face_uv=faces.copy(), texture=_texture(64),
                           skeleton=t["Skeleton"](names=tuple(n for n, _, _ in MIXAMO),
                                                  parents=parents, transforms=transforms),
                           joints=idx, weights=w)
    return t["glb_bytes"](mesh, "mixamo")


@pytest.fixture(scope="module")
def plain_glb() -> bytes:
    """An unskinned box (any GLB): no skeleton, no morph targets."""
    trimesh = pytest.importorskip("trimesh")
    box = trimesh.creation.box(extents=(0.6, 1.6, 0.4))
    box.apply_translation((0, 0.8, 0))
    return box.export(file_type="glb")


def _png(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def _renders() -> dict[str, bytes]:
    """Ten render-like PNGs (smooth shapes on black), as a build writes."""
    out = {}
    yy, xx = np.mgrid[0:512, 0:512]
    for k, name in enumerate(("front", "front_shaded", "side", "side_shaded", "back", "overlay",
                              "face_front", "face_34", "face_profile", "face_jaw_open")):
        body = ((xx - 256) / (60 + 6 * k)) ** 2 + ((yy - 256) / 200) ** 2 < 1
        img = np.zeros((512, 512, 3), np.uint8)
        img[body] = (np.stack([xx, yy, 255 - xx], -1)[body] // 2 + 60).astype(np.uint8)
        out[f"{name}.png"] = _png(img)
    return out


def _report(name: str = "toolkit") -> dict:
    """A build report with the fields the toolkit writes (a short version of a real one)."""
    return {
        "avatar": {"name": name, "preset": "balanced"},
        "plan": {"framing": "full_body", "view": "front", "face_visible": True,
                 "face_height_px": 47.9,
                 "stages": [{"name": "detect", "run": True, "reason": "always"},
                            {"name": "body_network", "run": True, "reason": "full body in view"},
                            {"name": "face_detail", "run": False,
                             "reason": "switched off in the configuration"}]},
        "mesh": {"vertices": 14978, "faces": 29988, "finite": True, "watertight": True,
                 "edge_manifold": True, "components": 1, "volume_m3": 0.0589,
                 "degenerate_faces": 0},
        "verify": {"silhouette_iou": 0.9128,
                   "keypoints": {"count": 21, "median_px": 3.0, "mean_px": 4.17}},
        "face": {"fit": {"landmark_error_iod": 0.01637, "landmark_error_iod_inner": 0.01393,
                         "iod_px": 26.6}, "morph_targets": ["jawOpen", "browInnerUp"]},
        "timings_s": {"load": 0.04, "detect": 2.75, "body_fit": 7.9, "export": 0.5,
                      "total": 25.2},
        "units": "metres, +Y up, facing +Z",
    }


def _gallery_items(thumb: bytes) -> list[dict]:
    return [
        {"key": "alice", "source": "photos/alice.jpg", "status": "ok", "seconds": 21.5,
         "iou": 0.91, "report_href": "alice/alice.html", "thumbnail": thumb},
        {"key": "cat", "source": "photos/cat.png", "status": "failed",
         "error_type": "NoPersonError", "error": "NoPersonError: no person found in cat.png",
         "seconds": 2.1, "iou": None, "report_href": None, "thumbnail": None},
        {"key": "bob", "source": "photos/bob.png", "status": "ok", "seconds": 14.0,
         "iou": 0.88, "report_href": "bob/bob.html", "thumbnail": "bob_renders/front.png"},
    ]


def _tiny_glb() -> bytes:
    """A minimal valid GLB header + JSON chunk (for page-content tests)."""
    body = json.dumps({"asset": {"version": "2.0"}}).encode()
    body += b" " * (-len(body) % 4)
    chunk = len(body).to_bytes(4, "little") + b"JSON" + body
    return b"glTF" + (2).to_bytes(4, "little") + (12 + len(chunk)).to_bytes(4, "little") + chunk


# -- page contents (no browser) ---------------------------------------------------------------

def _json_block(page: str, block_id: str):
    m = re.search(rf'<script type="application/json" id="{block_id}">(.*?)</script>', page, re.S)
    assert m, block_id
    return json.loads(m.group(1))


def _urls(page: str) -> list[str]:
    """Every src/href/action value and every http(s):// string in the page."""
    attrs = re.findall(r'\b(?:src|href|action)\s*=\s*["\']([^"\']*)', page)
    return attrs + re.findall(r"https?://[^\s\"'<>)]+", page)


def test_pages_are_deterministic_and_self_contained():
    glb, report, images = _tiny_glb(), _report(), _renders()
    a = report_html(glb, report, images, "toolkit report")
    assert a == report_html(glb, dict(report), dict(images), "toolkit report")
    items = _gallery_items(_png(np.zeros((8, 8, 3), np.uint8)))
    assert gallery_html(items, "batch") == gallery_html([dict(i) for i in items], "batch")
    assert viewer_html(glb, "v") == viewer_html(glb, "v")
    for page in (a, viewer_html(glb, "v"), gallery_html(items, "batch")):
        for url in _urls(page):
            # data: URIs, relative links and the XHTML namespace string inside three.js only
            assert (url.startswith("data:") or url == "http://www.w3.org/1999/xhtml"
                    or not re.match(r"^([a-z][a-z0-9+.-]*:|//)", url, re.I)), url
        assert "default-src 'none'" in page  # the CSP forbids any fetch


def test_report_sections_and_escaping():
    report = _report()
    report["plan"]["stages"].append({"name": "</script><script>alert(1)</script>", "run": False,
                                     "reason": "<b>bold</b> & co"})
    report["weird"] = float("nan")
    page = report_html(_tiny_glb(), report, _renders(), 'A "title" </script><b>')
    assert "<script>alert(1)" not in page and "<b>bold</b>" not in page
    assert "&lt;b&gt;bold&lt;/b&gt; &amp; co" in page
    assert "<title>A &quot;title&quot; &lt;/script&gt;&lt;b&gt;</title>" in page
    embedded = _json_block(page, "avatar-report")  # parses: `</` cannot end the block early
    assert embedded["plan"]["stages"][-1]["name"] == "</script><script>alert(1)</script>"
    assert embedded["weird"] is None  # NaN is not JSON
    assert "switched off in the configuration" in page and "skipped" in page
    assert "0.913" in page and "0.0164" in page and "25.2 s" in page  # IoU, landmarks, time
    assert page.count("<figure") == 10
    assert _json_block(page, "avatar-viewer-config")["view"] == "body"
    closeup = _report()
    closeup["plan"]["framing"] = "face_closeup"
    closeup["bust"] = {"depth_below_shoulders_m": 0.14}
    closeup["texture"] = {"seen_fraction": 0.25, "completed": {"upperleg.L": "default",
                                                              "hand.R": "twin hand.L"}}
    page = report_html(_tiny_glb(), closeup, {}, "close-up")
    assert _json_block(page, "avatar-viewer-config")["view"] == "face"  # opens on the face
    assert "cut 0.14 m below the shoulders" in page and "25% seen" in page
    assert "completed: hand.R, upperleg.L" in page


def test_report_reads_fields_defensively():
    for report in ({}, {"plan": "oops", "mesh": None, "verify": {"keypoints": 3},
                        "face": None, "timings_s": {"a": "x", "total": None},
                        "avatar": None},
                   {"plan": {"stages": [None, 3, {"run": False}]}, "face": {"fit": 1}}):
        page = report_html(_tiny_glb(), report, {}, "t")
        assert MISSING in page and "no renders" in page


def test_bad_inputs_raise_value_error():
    good = _tiny_glb()
    with pytest.raises(ValueError, match="glTF"):
        report_html(b"PK\x03\x04 not a glb at all", {}, {}, "t")
    with pytest.raises(ValueError, match="version"):
        viewer_html(b"glTF" + (1).to_bytes(4, "little") + good[8:], "t")
    with pytest.raises(ValueError, match="truncated"):
        viewer_html(good[:-4], "t")
    with pytest.raises(ValueError, match="bytes"):
        viewer_html("glTF", "t")
    with pytest.raises(ValueError, match="not a PNG"):
        report_html(good, {}, {"x.png": b"nope"}, "t")
    with pytest.raises(ValueError, match="report must be a dict"):
        report_html(good, [], {}, "t")
    with pytest.raises(ValueError, match="relative"):
        gallery_html([{"key": "a", "report_href": "https://example.org/a.html"}], "g")
    with pytest.raises(ValueError, match="relative"):
        gallery_html([{"key": "a", "thumbnail": "/abs/a.png"}], "g")
    with pytest.raises(ValueError, match="key"):
        gallery_html([{"status": "ok"}], "g")


def test_page_size_without_the_glb_is_under_1_mb():
    import base64

    glb = _tiny_glb()
    viewer = viewer_html(glb, "v").encode()
    report = report_html(glb, _report(), _renders(), "r").encode()
    b64 = len(base64.b64encode(glb))
    assert len(viewer) - b64 < 800_000  # three.js + viewer code + style
    assert len(report) - b64 <= 1_000_000


# -- in a browser -------------------------------------------------------------------------------

def _browser_missing() -> str | None:
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} missing (apt-get install chromium)"
    if shutil.which("node") is None:
        return "node missing (apt-get install nodejs)"
    if not (BROWSER_TOOLS / "node_modules" / "playwright-core").is_dir():
        return "tools/browser/node_modules missing (npm ci --prefix tools/browser)"
    return None


@pytest.fixture(scope="module")
def browser(tmp_path_factory, request):
    """Writes the pages, opens them all in one Chromium run, returns the results by name."""
    reason = _browser_missing()
    if reason:
        pytest.skip(f"browser check skipped: {reason}")
    toolkit_glb, mixamo_glb, plain_glb = (request.getfixturevalue(name) for name in
                                          ("toolkit_glb", "mixamo_glb", "plain_glb"))
    tmp = tmp_path_factory.mktemp("viewer")
    shots = Path(os.environ.get("AVATAR_VIEWER_SHOTS", tmp / "shots"))
    pages = {
        "toolkit": report_html(toolkit_glb, _report(), _renders(), "toolkit report"),
        "mixamo": viewer_html(mixamo_glb, "mixamo figure"),
        "plain": viewer_html(plain_glb, "a box"),
        "gallery": gallery_html(_gallery_items(_png(_texture(64))), "batch"),
    }
    jobs = []
    for name, page in pages.items():
        folder = tmp / name  # a folder per page, as the toolkit writes them
        folder.mkdir()
        path = folder / f"{name}.html"
        path.write_text(page, encoding="utf-8")
        if name == "gallery":  # bob's thumbnail is a file beside the gallery
            (folder / "bob_renders").mkdir()
            (folder / "bob_renders" / "front.png").write_bytes(_png(_texture(32)))
        jobs.append({"name": name, "kind": "gallery" if name == "gallery" else "viewer",
                     "html": str(path), "out": str(shots), "pose": "arms_up",
                     "sortKey": "seconds"})
    spec = tmp / "jobs.json"
    spec.write_text(json.dumps({"chromium": CHROMIUM, "jobs": jobs}))
    proc = subprocess.run(["node", str(CHECK_PAGE), str(spec)], capture_output=True, text=True,
                          timeout=BROWSER_TIMEOUT_S, check=False)
    assert proc.returncode == 0, f"check_page.mjs failed:\n{proc.stderr[-4000:]}"
    results = json.loads(proc.stdout)
    for name, result in results.items():
        assert "failed" not in result, f"{name}: {result['failed']}"
    return results


def _clean(result: dict) -> None:
    """No console errors, no page errors, nothing fetched from the network."""
    assert result["consoleErrors"] == [], result["consoleErrors"]
    assert result["pageErrors"] == [], result["pageErrors"]
    assert result["blockedRequests"] == [], result["blockedRequests"]


def _pixels(path: str) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"), np.int16)


def _changed_fraction(a: str, b: str) -> float:
    x, y = _pixels(a), _pixels(b)
    assert x.shape == y.shape
    return float((np.abs(x - y).max(axis=-1) > 24).mean())


def _assert_rendered(path: str) -> None:
    """The 3D view really drew the model: many pixels differ from the background, in many
    colours (lit and textured, not a flat silhouette)."""
    px = _pixels(path)
    background = px[2, 2]
    model = np.abs(px - background).max(axis=-1) > 30
    assert model.mean() > 0.01, f"{path}: nothing drawn ({model.mean():.4f})"
    colours = np.unique(px[model] // 8, axis=0)
    assert len(colours) > 50, f"{path}: only {len(colours)} colours"


def test_toolkit_report_in_browser(browser):
    r = browser["toolkit"]
    _clean(r)
    assert r["ready"] and r["error"] is None and r["view"] == "body"
    assert "SwiftShader" in (r["webglRenderer"] or "") or r["webglRenderer"]
    assert r["skinnedMeshes"] == 1 and r["bones"] == 104
    assert r["morphTargets"] == ["jawOpen", "browInnerUp"] == r["morphSliders"]
    assert set(r["poses"]) == {"arms_up", "walk", "turn_head"}
    assert set(r["mapped"]["upperArm"]) == {"upperarm01L", "upperarm01R"}  # three drops '.'
    assert not r["poseControlsHidden"] and not r["morphControlsHidden"]
    _assert_rendered(r["shots"]["before"])
    assert r["poseClicked"] == "arms_up"
    assert _changed_fraction(r["shots"]["before"], r["shots"]["after"]) > 0.005
    # arms up: the top of the drawn figure rises (the hands are above the head)
    top = [np.flatnonzero((np.abs(_pixels(r["shots"][k]) - _pixels(r["shots"][k])[2, 2])
                           .max(axis=-1) > 30).any(axis=1))[0] for k in ("before", "after")]
    assert top[1] < top[0] - 20, top
    assert r["morphSet"] == "jawOpen"
    assert _changed_fraction(r["shots"]["face_before"], r["shots"]["face_after"]) > 0.001
    assert Path(r["shots"]["page"]).stat().st_size > 10_000


def test_other_rig_in_browser(browser):
    r = browser["mixamo"]
    _clean(r)
    assert r["ready"] and r["bones"] == len(MIXAMO) and r["morphTargets"] == []
    assert r["morphControlsHidden"] and not r["poseControlsHidden"]
    assert set(r["mapped"]["upperArm"]) == {"mixamorigLeftArm", "mixamorigRightArm"}
    assert set(r["mapped"]["calf"]) == {"mixamorigLeftLeg", "mixamorigRightLeg"}
    _assert_rendered(r["shots"]["before"])
    assert _changed_fraction(r["shots"]["before"], r["shots"]["after"]) > 0.005


def test_unskinned_glb_in_browser(browser):
    r = browser["plain"]
    _clean(r)
    assert r["ready"] and r["skinnedMeshes"] == 0 and r["bones"] == 0
    assert r["poseControlsHidden"] and r["morphControlsHidden"] and r["faceViewHidden"]
    assert r["meshes"] == 1 and r["triangles"] == 12
    assert "after" not in r["shots"]


def test_gallery_in_browser(browser):
    r = browser["gallery"]
    _clean(r)
    rows = {row["key"]: row for row in r["initial"]}
    assert [row["key"] for row in r["initial"]] == ["alice", "cat", "bob"]
    assert rows["cat"]["status"] == "failed" and rows["cat"]["statusText"] == "failed"
    assert "NoPersonError" in rows["cat"]["error"] and "no person found" in rows["cat"]["error"]
    assert rows["alice"]["href"] == "alice/alice.html" and rows["alice"]["thumbLoaded"]
    assert rows["bob"]["thumbLoaded"]  # a relative image path, allowed by the gallery's CSP
    assert not rows["cat"]["thumb"]
    assert r["ascending"] == ["cat", "bob", "alice"]  # by seconds
    assert r["descending"] == ["alice", "bob", "cat"]
    assert r["ariaSort"] == "descending"


def test_avatar_view_writes_a_page_for_any_glb(plain_glb, tmp_path):
    from avatar.cli import main

    glb = tmp_path / "box.glb"
    glb.write_bytes(plain_glb)
    assert main(["view", str(glb), "--quiet"]) == 0
    page = (tmp_path / "box.html").read_text()
    assert "<title>box" in page and _json_block(page, "avatar-viewer-config") is not None
    assert main(["view", str(glb), "--quiet"]) == 5  # exists: --force to overwrite
    assert main(["view", str(glb), "--quiet", "--force", "-o", str(tmp_path / "v.html")]) == 0


def test_avatar_view_refuses_what_is_not_a_glb(tmp_path, capsys):
    from avatar.cli import main

    bad = tmp_path / "photo.glb"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not a model")
    assert main(["view", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "is not a usable GLB file" in err
    assert main(["view", str(tmp_path / "missing.glb")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert not (tmp_path / "photo.html").exists()
