"""Scans as researchers have them (avatar.eval.scans) and the THuman evaluation's robustness.

The scan reader, repairs and checks are pure and tested directly; the end-to-end runs of
``scripts/evaluate_thuman.py`` use an injected builder (no avatar is built), which returns the
scan itself as the prediction through a camera that matches the render, so the right answer
(Chamfer 0) is known.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from avatar.eval import scans as S
from script_loader import load_script


# --------------------------------------------------------------------------------------------
# a corpus of broken scans
# --------------------------------------------------------------------------------------------

def icosphere(level: int = 3):
    """(V, 3), (F, 3) outward unit icosphere."""
    import trimesh

    m = trimesh.creation.icosphere(level)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def body_like(level: int = 3):
    """A closed, outward, person-sized ellipsoid (metres, +Y up, 1.7 m tall) with UVs."""
    v, f = icosphere(level)
    v = v * np.array([0.25, 0.85, 0.15]) + np.array([0.1, 0.85, -0.05])
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    uv = np.stack((0.5 + np.arctan2(n[:, 0], n[:, 2]) / (2 * np.pi),
                   0.5 + np.arcsin(np.clip((v[:, 1] - 0.85) / 0.85, -1, 1)) / np.pi), axis=1)
    return v, f, uv


def obj_bytes(v, f, uv=None, mtl: str | None = "material0.mtl") -> bytes:
    lines = ["# test scan"] + ([f"mtllib {mtl}", "usemtl material0"] if mtl else [])
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
    if uv is not None:
        lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv.tolist()]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (f + 1).tolist()]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in (f + 1).tolist()]
    return ("\n".join(lines) + "\n").encode()


def texture_jpeg(size: int = 64) -> bytes:
    from PIL import Image

    y, x = np.mgrid[0:size, 0:size]
    img = np.stack((x * 255 // size, y * 255 // size, np.full_like(x, 128)), axis=-1)
    buf = io.BytesIO()
    Image.fromarray(img.astype(np.uint8)).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


MTL = b"newmtl material0\nKa 1 1 1\nKd 1 1 1\nmap_Kd material0.jpeg\n"


def _write_subject(root: Path, sid: str, obj: bytes | None, mtl: bytes | None = MTL,
                   texture: bool | bytes = True) -> None:
    """One scan folder; ``texture``: True (a test gradient), False (none) or JPEG bytes."""
    d = root / "scans" / sid
    d.mkdir(parents=True, exist_ok=True)
    if obj is not None:
        (d / f"{sid}.obj").write_bytes(obj)
    if mtl is not None:
        (d / "material0.mtl").write_bytes(mtl)
    if texture is not False:
        (d / "material0.jpeg").write_bytes(texture_jpeg() if texture is True else texture)


#: case -> (expected subject status, expected words in the scan's issues or error)
CORPUS = {
    "good": ("ok", []),
    "inward": ("ok", ["wound inwards"]),
    "mixed_winding": ("ok", ["re-wound"]),
    "holes": ("ok", ["open:"]),
    "small_hole": ("ok", ["open:"]),
    "two_pieces": ("ok", ["2 pieces"]),
    "non_manifold": ("ok", ["non-manifold"]),
    "nan_vertex": ("ok", ["non-finite"]),
    "quads_negative": ("ok", []),
    "missing_texture": ("ok", ["texture missing"]),
    "bad_mtl": ("ok", ["not valid UTF-8"]),
    "empty": ("failed", ["EmptyScanError"]),
    "no_faces": ("failed", ["EmptyScanError"]),
    "missing_scan": ("failed", ["ScanNotFoundError"]),
}


def make_corpus(root: Path, base=None, cases=CORPUS, texture: bool | bytes = True) -> list[str]:
    """Write a THuman2.0-layout folder of broken scans (ids = case names): ``base`` is
    (vertices, faces, uv per vertex) of a good closed outward scan (default
    :func:`body_like`), ``texture`` its JPEG bytes (default a test gradient)."""
    v, f, uv = base if base is not None else body_like()

    def write_subject(root, sid, obj, mtl=MTL, texture=texture):
        _write_subject(root, sid, obj, mtl, texture)

    rng = np.random.default_rng(0)
    centroid = v[f].mean(axis=1)
    lo, hi = v[:, 1].min(), v[:, 1].max()
    for case in cases:
        if case == "good":
            write_subject(root, case, obj_bytes(v, f, uv))
        elif case == "inward":
            write_subject(root, case, obj_bytes(v, f[:, ::-1], uv))
        elif case == "mixed_winding":
            ff = f.copy()
            sel = rng.random(len(f)) < 0.3
            ff[sel] = ff[sel][:, ::-1]
            write_subject(root, case, obj_bytes(v, ff, uv))
        elif case == "holes":  # open under the feet and at the crown
            margin = 0.04 * (hi - lo)
            keep = (centroid[:, 1] > lo + margin) & (centroid[:, 1] < hi - margin)
            write_subject(root, case, obj_bytes(v, f[keep][:, ::-1], uv))
        elif case == "small_hole":
            keep = np.ones(len(f), bool)
            keep[int(np.argmin(centroid[:, 1]))] = False
            write_subject(root, case, obj_bytes(v, f[keep], uv))
        elif case == "two_pieces":  # a floating blob beside the body
            sv, sf = icosphere(2)
            sv = sv * 0.05 + np.array([0.6, 1.0, 0.0])
            suv = np.full((len(sv), 2), 0.5)
            write_subject(root, case, obj_bytes(np.vstack((v, sv)), np.vstack((f, sf + len(v))),
                                                np.vstack((uv, suv))))
        elif case == "non_manifold":  # a fin on one edge: three faces share it
            a, b = f[0, 0], f[0, 1]
            tip = v[[a, b]].mean(axis=0) + np.array([0.0, 0.0, 0.3])
            write_subject(root, case, obj_bytes(np.vstack((v, tip)),
                                                np.vstack((f, [[a, b, len(v)]])),
                                                np.vstack((uv, [[0.5, 0.5]]))))
        elif case == "nan_vertex":
            vv = v.copy()
            vv[7] = np.nan
            write_subject(root, case, obj_bytes(vv, f, uv))
        elif case == "quads_negative":  # a quad and negative (relative) indices
            a, b, c = f[0]
            cyc = np.concatenate((f, f[:, :1]), axis=1)
            nb = next(i for i in range(1, len(f)) for k in range(3)
                      if cyc[i, k] == a and cyc[i, k + 1] == c)
            d = int(f[nb][~np.isin(f[nb], [a, c])][0])
            nv = len(v)
            rest = [i for i in range(1, len(f)) if i != nb]
            lines = [f"v {x} {y} {z}" for x, y, z in v.tolist()]
            lines += [f"f {a + 1} {b + 1} {c + 1} {d + 1}"]
            lines += [f"f {p - nv} {q - nv} {r - nv}" for p, q, r in f[rest].tolist()]
            write_subject(root, case, ("\n".join(lines) + "\n").encode(), mtl=None,
                          texture=False)
        elif case == "missing_texture":
            write_subject(root, case, obj_bytes(v, f, uv), texture=False)
        elif case == "bad_mtl":  # Latin-1 bytes in the MTL
            write_subject(root, case, obj_bytes(v, f, uv),
                          mtl="# matériau \xe9t\xe9 \xff\n".encode("latin-1") + MTL)
        elif case == "empty":
            write_subject(root, case, b"")
        elif case == "no_faces":
            write_subject(root, case, obj_bytes(v, np.zeros((0, 3), np.int64)))
        elif case == "missing_scan":
            write_subject(root, case, None)
        else:
            raise ValueError(case)
    (root / "all.txt").write_text("".join(f"{c}\n" for c in cases))
    return list(cases)


# --------------------------------------------------------------------------------------------
# pure functions: repair, orientation, topology
# --------------------------------------------------------------------------------------------

def _volume(v, f):
    return S.topology(v, f)["volume"]


def test_orient_outward_turns_an_inward_sphere_outwards():
    v, f = icosphere(3)
    fo, info = S.orient_outward(v, f[:, ::-1])
    assert _volume(v, fo) == pytest.approx(_volume(v, f))
    assert info["rewound_faces"] == len(f) and "wound inwards" in info["orientation"]
    fo, info = S.orient_outward(v, f)
    assert np.array_equal(fo, f) and info["orientation"] == "outward as read"


def test_consistent_winding_repairs_randomly_flipped_faces():
    v, f = icosphere(3)
    rng = np.random.default_rng(1)
    ff = f.copy()
    sel = rng.random(len(f)) < 0.4
    ff[sel] = ff[sel][:, ::-1]
    fo, info = S.orient_outward(v, ff)
    assert info["inconsistent_edges"] == 0
    assert S.topology(v, fo)["volume"] == pytest.approx(4 / 3 * np.pi, rel=0.03)
    # every face now winds as the outward original (same triangle, same cyclic order)
    canon = lambda t: tuple(np.roll(t, -int(np.argmin(t))))  # noqa: E731
    assert [canon(t) for t in fo] == [canon(t) for t in f]


def test_each_piece_is_oriented_by_itself():
    v, f = icosphere(2)
    v2 = np.vstack((v, v * 0.3 + 3.0))
    f2 = np.vstack((f, f[:, ::-1] + len(v)))  # the second piece inward
    fo, info = S.orient_outward(v2, f2)
    assert info["flipped_patches"] == 1
    topo = S.topology(v2, fo)
    assert topo["components"] == 2
    assert topo["volume"] == pytest.approx(4 / 3 * np.pi * (1 + 0.027), rel=0.05)


def test_an_open_patch_is_oriented_from_its_piece_centre():
    v, f = icosphere(3)
    keep = v[f].mean(axis=1)[:, 1] > -0.5  # a big hole at the bottom
    fo, _ = S.orient_outward(v, f[keep][:, ::-1])
    n = np.cross(v[fo[:, 1]] - v[fo[:, 0]], v[fo[:, 2]] - v[fo[:, 0]])
    assert (np.einsum("ij,ij->i", n, v[fo].mean(axis=1)) > 0).all()  # all point away


def test_a_flat_sheet_is_left_undetermined():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    fo, info = S.orient_outward(v, f)
    assert np.array_equal(fo, f) and info["undetermined_patches"] == 1


def test_a_moebius_strip_is_reported_non_orientable():
    n = 24
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack((np.cos(t), np.sin(t), np.zeros(n)), axis=1)
    width = 0.2 * np.stack((np.cos(t / 2) * np.cos(t), np.cos(t / 2) * np.sin(t),
                            np.sin(t / 2)), axis=1)
    v = np.vstack((ring + width, ring - width))
    f = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, n + i
        c, d = (j, n + j) if j else (n + j, j)  # the half twist joins top to bottom
        f += [[a, b, d], [a, d, c]]
    _, info = S.consistent_winding(np.array(f), len(v))
    assert info["inconsistent_edges"] >= 1


def test_topology_counts_holes_pieces_and_non_manifold_edges():
    v, f = icosphere(3)
    t = S.topology(v, f)
    assert (t["holes"], t["boundary_edges"], t["non_manifold_edges"], t["components"]) == \
        (0, 0, 0, 1)
    keep = v[f].mean(axis=1)[:, 1] > -0.8
    t = S.topology(v, f[keep])
    cap = np.pi * (1 - 0.8 ** 2)  # the hole is a disc of radius 0.6 (slightly less: facets)
    assert t["holes"] == 1
    assert t["hole_area_share"] == pytest.approx(cap / (4 * np.pi), rel=0.3)
    fin = np.vstack((f, [[f[0, 0], f[0, 1], 0]]))
    vv = np.vstack((v, [[0, 0, 5.0]]))
    fin[-1, 2] = len(v)
    assert S.topology(vv, fin)["non_manifold_edges"] == 1


def test_clean_mesh_counts_what_it_drops():
    v, f = icosphere(2)
    v = v.copy()
    v[3] = np.nan
    f2 = np.vstack((f, f[:4], [[0, 0, 1]], [[0, 1, 10_000]], [[-1, 2, 3]]))
    cv, cf, _, counts = S.clean_mesh(v, f2)
    assert counts["non_finite_vertices"] == 1
    assert counts["invalid_faces"] == 2 and counts["degenerate_faces"] == 1
    assert counts["duplicate_faces"] == 4 - int(np.isin(f[:4], 3).any(axis=1).sum())
    assert counts["faces_on_non_finite_vertices"] == int(np.isin(f2[:-2], 3).any(axis=1).sum())
    assert np.isfinite(cv).all() and cf.max() < len(cv)


# --------------------------------------------------------------------------------------------
# the reader
# --------------------------------------------------------------------------------------------

def test_read_obj_polygons_negative_indices_and_corner_forms(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                 "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1 4/4/1\nf -4//1 -2//1 -1//1\n")
    raw = S.read_obj(p)
    assert raw.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]
    assert "info: 1 polygons fan-triangulated" in raw.notes


def test_read_obj_vertex_colours_and_latin1_comments(tmp_path):
    p = tmp_path / "c.obj"
    p.write_bytes("# caf\xe9\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n"
                  .encode("latin-1"))
    raw = S.read_obj(p)
    assert raw.colours.tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255]]
    assert raw.texture == "vertex colours"
    assert any("UTF-8" in n for n in raw.notes)


def test_read_obj_texture_colours_the_vertices(tmp_path):
    v, f, uv = body_like(2)
    _write_subject(tmp_path, "t", obj_bytes(v, f, uv))
    raw = S.read_obj(tmp_path / "scans" / "t" / "t.obj")
    assert raw.texture.startswith("ok: material0.jpeg 64x64")
    # the test texture's red channel runs with u
    red = raw.colours[:, 0].astype(float)
    assert np.corrcoef(red, uv[:, 0])[0, 1] > 0.9


@pytest.mark.parametrize("case", ["empty", "no_faces", "missing_scan"])
def test_unusable_scans_raise_typed_errors(tmp_path, case):
    make_corpus(tmp_path, cases={case: CORPUS[case]})
    with pytest.raises(S.ScanError) as err:
        S.prepare_scan(tmp_path / "scans" / case / f"{case}.obj")
    assert type(err.value).__name__ == CORPUS[case][1][0]
    assert str(tmp_path) in str(err.value)


@pytest.mark.parametrize("case", [c for c, (s, _) in CORPUS.items() if s == "ok"])
def test_usable_scans_prepare_with_their_issues_named(tmp_path, case):
    make_corpus(tmp_path, cases={case: CORPUS[case]})
    scan = S.prepare_scan(tmp_path / "scans" / case / f"{case}.obj")
    assert np.isfinite(scan.vertices).all()
    assert np.ptp(scan.vertices[:, 1]) == pytest.approx(1.8)
    assert scan.check.volume_m3 > 0  # wound outwards whatever the file did
    issues = " | ".join(scan.check.issues())
    for word in CORPUS[case][1]:
        assert word in issues, issues
    if not CORPUS[case][1]:
        assert scan.check.status == "ok", issues
    json.dumps(scan.check.to_dict())
    assert np.allclose(scan.from_file(scan.file_vertices), scan.vertices)
    assert np.allclose(scan.to_file(scan.vertices), scan.file_vertices)


def test_occupancy_reliability_follows_the_holes(tmp_path):
    make_corpus(tmp_path, cases={c: CORPUS[c] for c in ("good", "holes", "small_hole")})
    get = lambda c: S.prepare_scan(tmp_path / "scans" / c / f"{c}.obj").check  # noqa: E731
    assert get("good").occupancy_reliable == (True, "closed surface")
    ok, why = get("small_hole").occupancy_reliable
    assert ok and "nearly closed" in why
    ok, why = get("holes").occupancy_reliable
    assert not ok and "holes span" in why


# --------------------------------------------------------------------------------------------
# the evaluation script, end to end, with a builder that returns the scan itself
# --------------------------------------------------------------------------------------------

class PerfectBuilder:
    """Stands in for ``avatar.build``: returns the subject's own scan, in the render's view
    frame, through a camera of ``px_per_unit`` pixels per unit centred on the image given.

    ``views(sid, angle) -> (vertices (V, 3) in the view frame, faces, px_per_unit)``."""

    def __init__(self, views):
        self.views = views
        self.calls = []

    def __call__(self, image, config, name):
        sid, angle = name.rsplit("@", 1)
        self.calls.append((sid, float(angle), image.shape))
        v, f, px = self.views(sid, float(angle))
        h, w = image.shape[:2]
        mesh = SimpleNamespace(vertices=v, faces=f)
        camera = {"scale_px_per_m": px, "cx": w / 2, "cy": h / 2}
        return SimpleNamespace(mesh=mesh, fit=None, mask=None,
                               report={"fit": {"camera": camera}, "verify": {}})


def own_views(data: Path):
    from avatar.eval.thuman import rotation_y

    cache = {}

    def views(sid, angle):
        if sid not in cache:
            cache[sid] = S.prepare_scan(data / "scans" / sid / f"{sid}.obj")
        scan = cache[sid]
        return scan.vertices @ rotation_y(angle).T, scan.faces, 256.0
    return views


def run_script(argv, builder, capsys):
    mod = load_script("evaluate_thuman")
    rc = mod.main([str(a) for a in argv], builder=builder)
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    return rc, out


def _check_rows(out: Path) -> dict:
    """Every corpus case has its row with the expected status and words; the results."""
    report = (out / "report.md").read_text()
    results = {}
    for sid, (status, words) in CORPUS.items():
        res = json.loads((out / "subjects" / f"{sid}.json").read_text())
        assert res["status"] == status, (sid, res.get("error"))
        text = res.get("error", "") + " ".join(res.get("scan_check", {}).get("issues", []))
        for word in words:
            assert word in text, (sid, text)
        assert f"| {sid} | {status} |" in report
        if status == "ok":
            assert res["scan_check"]["volume_m3"] > 0
        results[sid] = res
    assert "3 failed" in report
    assert (out / "results.csv").is_file() and (out / "scans.csv").is_file()
    assert not list(out.rglob("*.part"))
    return results


def test_broken_corpus_gives_a_row_per_scan_and_exit_10(tmp_path, capsys):
    """Every broken scan evaluated from its render (the references apart, below)."""
    data = tmp_path / "data"
    ids = make_corpus(data)
    out = tmp_path / "out"
    rc, printed = run_script([data, "--views", "0", "--out", out, "--no-references"],
                             PerfectBuilder(own_views(data)), capsys)
    assert rc == 10 and len(ids) == len(CORPUS)
    report = (out / "report.md").read_text()
    assert "| 0° | 11 | 11 | 0 | 0 | 0 | 0 |" in report  # detection: 11 usable scans' views
    for sid, res in _check_rows(out).items():
        if res["status"] == "ok":
            a = res["views"]["0"]["avatar"]
            assert a["chamfer_icon"] < 0.05, (sid, a["chamfer_icon"])  # the scan itself
            assert a["normal"] < 0.02 and a["stray_5cm"] == 0.0


def test_broken_corpus_references_are_made_or_skipped_with_a_reason(tmp_path, capsys):
    """The references of every broken scan (no views: scans and references only): the
    marching-cubes floor where the occupancy is reliable, else skipped with the reason."""
    data = tmp_path / "data"
    make_corpus(data)
    out = tmp_path / "out"
    rc, _ = run_script([data, "--views", "", "--out", out, "--mc-resolution", "48"], None,
                       capsys)
    assert rc == 10
    results = _check_rows(out)
    holes = results["holes"]["references"]["gt-mc"]
    assert "holes span" in holes.get("skipped", ""), holes
    good = results["good"]["references"]
    assert good["gt-mc"]["chamfer_icon"] < 3.0
    assert good["gt-body"] == {"skipped": "no body fit in the dataset"}
    for sid, res in results.items():
        if res["status"] == "ok":
            mc = res["references"]["gt-mc"]
            assert "chamfer_icon" in mc or "skipped" in mc, (sid, mc)


def test_all_good_exits_0_and_a_rerun_resumes(tmp_path, capsys):
    data = tmp_path / "data"
    make_corpus(data, cases={c: CORPUS[c] for c in ("good", "inward", "empty")})
    out = tmp_path / "out"
    builder = PerfectBuilder(own_views(data))
    rc, _ = run_script([data, "--views", "0", "--out", out, "--subjects", "good,inward",
                        "--no-references"], builder, capsys)
    assert rc == 0 and len(builder.calls) == 2
    rc, printed = run_script([data, "--views", "0", "--out", out, "--no-references"], builder,
                             capsys)
    assert rc == 10 and "2 already done, 1 to go" in printed.out
    rc, printed = run_script([data, "--views", "0", "--out", out, "--no-references"], builder,
                             capsys)
    assert "3 already done, 0 to go" in printed.out  # the empty scan's failure is final
    # ... until its file changes: the scan re-exported, the subject is redone
    good = data / "scans" / "good" / "good.obj"
    (data / "scans" / "empty" / "empty.obj").write_bytes(good.read_bytes())
    rc, printed = run_script([data, "--views", "0", "--out", out, "--no-references"], builder,
                             capsys)
    assert rc == 0 and "2 already done, 1 to go" in printed.out
    rc, printed = run_script([data, "--views", "90", "--out", out, "--no-references",
                              "--limit", "1"], builder, capsys)
    assert "1 subjects, 0 already done, 1 to go" in printed.out  # other views: redone


def test_unknown_subjects_and_a_missing_dataset_are_usage_errors(tmp_path, capsys):
    data = tmp_path / "data"
    make_corpus(data, cases={"good": CORPUS["good"]})
    rc, printed = run_script([data, "--subjects", "good,nobody"], None, capsys)
    assert rc == 2 and "nobody" in printed.err
    rc, printed = run_script([tmp_path / "nothing"], None, capsys)
    assert rc == 2 and "THuman2.0-layout" in printed.err


def test_a_build_error_becomes_a_failed_view(tmp_path, capsys):
    import avatar

    data = tmp_path / "data"
    make_corpus(data, cases={"good": CORPUS["good"]})

    def fails(image, config, name):
        raise avatar.errors.FitError("the fit diverged (test)")

    rc, _ = run_script([data, "--views", "0,90", "--out", tmp_path / "o", "--no-references"],
                       fails, capsys)
    res = json.loads((tmp_path / "o" / "subjects" / "good.json").read_text())
    assert rc == 10 and res["status"] == "failed" and res["final"]
    assert "FitError" in res["views"]["0"]["avatar"]["error"]


def test_a_person_not_found_in_one_view_is_a_partial_subject_counted_per_view(tmp_path, capsys):
    import avatar

    data = tmp_path / "data"
    make_corpus(data, cases={"good": CORPUS["good"]})
    perfect = PerfectBuilder(own_views(data))

    def blind_from_the_side(image, config, name):
        if name.endswith("@90"):
            raise avatar.errors.NoPersonError("no person (test)")
        return perfect(image, config, name)

    out = tmp_path / "o"
    rc, _ = run_script([data, "--views", "0,90", "--out", out, "--no-references"],
                       blind_from_the_side, capsys)
    res = json.loads((out / "subjects" / "good.json").read_text())
    assert rc == 10 and res["status"] == "partial" and res["final"]
    side = res["views"]["90"]["avatar"]
    assert side["stage"] == "build" and len(side["detection"]["attempts"]) == 3
    assert res["views"]["0"]["avatar"]["detection"]["used"] == "as rendered"
    report = (out / "report.md").read_text()
    assert "| 0° | 1 | 1 | 0 | 0 | 0 | 0 |" in report
    assert "| 90° | 1 | 0 | 0 | 0 | 1 | 0 |" in report


def test_a_renderer_failure_is_a_failed_view_redone_on_a_rerun(tmp_path, capsys, monkeypatch):
    import avatar
    import avatar.eval.thuman as T

    data = tmp_path / "data"
    make_corpus(data, cases={"good": CORPUS["good"]})

    def no_gl(scan, angle):
        raise avatar.errors.RenderError("the headless renderer could not start (test)")

    monkeypatch.setattr(T, "render_scan", no_gl)
    out = tmp_path / "o"
    rc, _ = run_script([data, "--views", "0", "--out", out, "--no-references"],
                       PerfectBuilder(own_views(data)), capsys)
    res = json.loads((out / "subjects" / "good.json").read_text())
    assert rc == 10 and res["views"]["0"]["avatar"]["stage"] == "render"
    assert "RenderError" in res["error"] and not res["final"]


def test_an_unexpected_error_is_recorded_not_raised(tmp_path, capsys):
    data = tmp_path / "data"
    make_corpus(data, cases={"good": CORPUS["good"]})

    def bug(image, config, name):
        raise ZeroDivisionError("a bug")

    rc, _ = run_script([data, "--views", "0", "--out", tmp_path / "o", "--no-references"],
                       bug, capsys)
    res = json.loads((tmp_path / "o" / "subjects" / "good.json").read_text())
    assert rc == 10 and res["stage"] == "unexpected" and not res["final"]
    assert "ZeroDivisionError" in res["traceback"]


# --------------------------------------------------------------------------------------------
# detection on renders
# --------------------------------------------------------------------------------------------

def test_a_person_not_found_is_retried_with_a_margin():
    import avatar

    mod = load_script("evaluate_thuman")
    seen = []

    def picky(image, config, name):
        seen.append(image.shape)
        if image.shape[0] < 800:
            raise avatar.errors.NoPersonError("no person (test)")
        return "built"

    rgba = np.zeros((512, 512, 4), np.uint8)
    rgba[100:400, 200:300] = 200
    built, rec = mod.build_view(rgba, None, picky, "x@0")
    assert built == "built" and rec["used"] == "padded 50%"
    assert [a["result"].split(":")[0] for a in rec["attempts"]] == \
        ["NoPersonError", "NoPersonError", "built"]
    assert rec["offset"] == [256, 256] and seen[-1] == (1024, 1024, 4)
    built, rec = mod.build_view(rgba, None, lambda *a: (_ for _ in ()).throw(
        avatar.errors.NoPersonError("never")), "x@0")
    assert built is None and "NoPersonError" in rec["error"] and len(rec["attempts"]) == 3


def test_matte_from_a_plain_background():
    from avatar.eval.thuman import matte_from_background

    rgb = np.zeros((64, 64, 3), np.uint8)
    rgb[10:50, 20:40] = (120, 90, 60)
    alpha, why = matte_from_background(rgb)
    assert alpha is not None and "plain background" in why
    assert (alpha[10:50, 20:40] == 255).all() and alpha.sum() == 255 * 40 * 20
    noisy = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert matte_from_background(noisy)[0] is None


def test_view_from_pixels_undoes_the_camera_padding_and_downscaling():
    from avatar.eval.thuman import view_from_pixels

    rng = np.random.default_rng(3)
    truth = rng.normal(size=(50, 3)) * 0.4  # view-frame metres
    px = 256.0
    size, off = (512, 512), (128, 128)
    padded = (size[0] + 2 * off[0], size[1] + 2 * off[1])
    k = 0.5  # the build worked at half size
    # the build's world: any scale and origin; its camera maps it onto the processed image
    s_p, shift = 180.0, np.array([0.3, -0.2, 0.7])
    world = (truth - shift) * (px * k / s_p)
    u = (truth[:, 0] * px + size[0] / 2 + off[0]) * k
    v = (size[1] / 2 - truth[:, 1] * px + off[1]) * k
    cx = float(np.mean(u - s_p * world[:, 0]))
    cy = float(np.mean(v + s_p * world[:, 1]))
    cam = {"scale_px_per_m": s_p, "cx": cx, "cy": cy}
    out = view_from_pixels(world, cam, size, off, px, float(truth[:, 2].mean()),
                           processed_size=(padded[0] * k, padded[1] * k))
    assert np.allclose(out, truth, atol=1e-9)


def test_depth_is_placed_by_the_surface_not_its_tessellation():
    """The same surface, one half tessellated 16 times as finely: the vertex mean moves toward
    the fine half, the area mean does not, and view_from_pixels places both meshes alike."""
    import trimesh

    from avatar.eval.thuman import surface_mean, view_from_pixels

    box = trimesh.creation.box(extents=(0.4, 1.6, 0.3))
    v, f = np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)
    front = v[f][:, :, 2].mean(axis=1) > 0.1  # the +z face's two triangles
    fine = trimesh.Trimesh(v, f[front], process=False).subdivide().subdivide()
    fv = np.concatenate((v, np.asarray(fine.vertices)))
    ff = np.concatenate((f[~front], np.asarray(fine.faces) + len(v)))
    np.testing.assert_allclose(surface_mean(v, f), 0.0, atol=1e-12)
    np.testing.assert_allclose(surface_mean(fv, ff), 0.0, atol=1e-12)
    assert surface_mean(fv)[2] > 0.05  # the vertex mean follows the fine half
    cam = {"scale_px_per_m": 256.0, "cx": 256.0, "cy": 256.0}
    coarse = view_from_pixels(v, cam, (512, 512), (0, 0), 256.0, 0.7, pred_faces=f)
    dense = view_from_pixels(fv, cam, (512, 512), (0, 0), 256.0, 0.7, pred_faces=ff)
    np.testing.assert_allclose(surface_mean(coarse, f)[2], 0.7, atol=1e-12)
    np.testing.assert_allclose(dense[:len(v)], coarse, atol=1e-12)


def test_the_benchmarks_scan_frame_is_the_view_frame_turned_back():
    """to_scan_frame (the benchmarks') is view_from_pixels on an unpadded 512-px render at 256
    px per metre, then the view's turn undone: written out by hand here."""
    from avatar.eval.thuman import rotation_y, to_scan_frame

    rng = np.random.default_rng(4)
    pred = rng.normal(size=(30, 3)) * 0.5
    cam = {"scale_px_per_m": 210.0, "cx": 250.0, "cy": 270.0}
    gt_rotated = rng.normal(size=(10, 3)) + [0, 0, 0.3]
    x = (210.0 * pred[:, 0] + 250.0 - 256.0) / 256.0
    y = (256.0 + 210.0 * pred[:, 1] - 270.0) / 256.0
    z = pred[:, 2] * 210.0 / 256.0
    z = z - z.mean() + gt_rotated[:, 2].mean()
    want = np.stack((x, y, z), axis=1) @ rotation_y(120.0)
    assert np.allclose(to_scan_frame(pred, cam, 120.0, gt_rotated), want, atol=1e-12)


def test_a_render_with_an_alpha_matte_finds_its_person_on_every_attempt():
    """The synthetic person 1002 (bending) rendered as the evaluation renders (RGBA, the alpha
    its silhouette, a plain background), from the front and from behind: MediaPipe finds one
    person as rendered and on every padded retry (the detector composites the matte on its
    backdrop; a margin never loses the person). Measured with mediapipe 0.10: found on all
    attempts, so the retries are a safety net, not shown here to be needed."""
    from avatar.body.model import load_body_model
    from avatar.config import DetectConfig
    from avatar.eval.thuman import DETECTION_ATTEMPTS, detection_input, render_view
    from avatar.pipeline import get_detector
    from avatar.stages.io import load_photo
    from avatar.synth.people import clothed_mesh, sample_person

    person = clothed_mesh(sample_person(1002), load_body_model(), resolution=160,
                          target_faces=50_000)
    v = person.vertices.astype(np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = (v - (lo + hi) / 2) * (1.8 / (hi[1] - lo[1]))
    for angle in (0.0, 180.0):
        rgba = render_view(v, person.faces, person.colors, angle, 0)
        assert 0.02 < (rgba[..., 3] == 0).mean() < 0.98  # a real matte
        found = []
        for _, pad in DETECTION_ATTEMPTS:
            photo = load_photo(detection_input(rgba, pad)[0])
            assert photo.alpha is not None
            found.append(len(get_detector(DetectConfig()).detect(photo.rgb, photo.alpha).persons))
        assert found == [1] * len(DETECTION_ATTEMPTS), (angle, found)


@pytest.mark.slow
def test_a_two_million_face_scan_is_read_checked_and_scored(tmp_path, capsys):
    import time

    v, f = icosphere(8)  # 1.31 M faces; with three blobs of 0.33 M: 2.29 M, all wound inwards
    v2, f2 = icosphere(7)
    pieces_v, pieces_f = [v * [0.25, 0.85, 0.15]], [f[:, ::-1]]
    for k in range(3):
        pieces_f.append(f2[:, ::-1] + sum(len(x) for x in pieces_v))
        pieces_v.append(v2 * 0.1 + [0.6, 0.5 - 0.4 * k, 0])
    v, f = np.vstack(pieces_v), np.vstack(pieces_f)
    assert len(f) >= 2_000_000
    data = tmp_path / "data"
    _write_subject(data, "big", obj_bytes(v, f, None, mtl=None), mtl=None, texture=False)
    (data / "all.txt").write_text("big\n")
    t = time.perf_counter()
    scan = S.prepare_scan(data / "scans" / "big" / "big.obj")
    assert time.perf_counter() - t < 120
    assert scan.check.components == 4 and scan.check.volume_m3 > 0
    assert scan.check.faces == len(f) and "wound inwards" in scan.check.orientation
    rc, _ = run_script([data, "--views", "0", "--out", tmp_path / "o", "--mc-resolution", "64"],
                       PerfectBuilder(own_views(data)), capsys)
    res = json.loads((tmp_path / "o" / "subjects" / "big.json").read_text())
    assert rc == 0 and res["views"]["0"]["avatar"]["chamfer_icon"] < 0.05
