"""ICON's render layout (avatar.eval.icon_layout): the calib reader against hand-made calibs
whose projection is known, the layout writer against its own renders, and
``scripts/evaluate_thuman.py --renders`` end to end with an injected builder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from avatar.eval import icon_layout as L
from avatar.eval import scans as S
from test_eval_scans import CORPUS, PerfectBuilder, make_corpus, own_views, run_script

# ICON's calib of a scan with scan_scale 1 (1.8 m tall), centre (10, 90, -5) cm, view 90
# degrees, ortho_ratio 0.4 at 512 px, as its render script writes it (np.savetxt):
# extrinsic [R | -R c] over intrinsic diag(k, -k, k, 1), k = 1 / 0.4 / 256 = 1 / 102.4.
HAND_CALIB = """\
6.123233995736766e-17 0.0 1.0 5.0
0.0 1.0 0.0 -90.0
-1.0 0.0 6.123233995736766e-17 10.0
0.0 0.0 0.0 1.0
0.009765625 0.0 0.0 0.0
0.0 -0.009765625 0.0 0.0
0.0 0.0 0.009765625 0.0
0.0 0.0 0.0 1.0
"""
CENTRE = np.array([10.0, 90.0, -5.0])


def test_a_hand_made_calib_projects_as_known(tmp_path):
    path = tmp_path / "090.txt"
    path.write_text(HAND_CALIB)
    P = L.read_calib(path)
    # the centre goes to the middle of the image
    assert np.allclose(L.to_ndc(CENTRE[None], P), 0, atol=1e-12)
    # 102.4 cm up: the top edge (y up after ICON's flip; the calib itself has y down)
    assert np.allclose(L.to_ndc((CENTRE + [0, 102.4, 0])[None], P), [[0, 1, 0]], atol=1e-12)
    assert np.allclose((P[:3, :3] @ [0, 102.4, 0])[1], -1.0)
    # turned 90 degrees about +Y: the scan's +X points away from the camera (-Z)
    assert np.allclose(L.to_ndc((CENTRE + [102.4, 0, 0])[None], P), [[0, 0, -1]], atol=1e-12)
    # and its +Z to the image's right
    assert np.allclose(L.to_ndc((CENTRE + [0, 0, 51.2])[None], P), [[0.5, 0, 0]], atol=1e-12)
    assert L.ndc_per_unit(P) == pytest.approx(1 / 102.4)
    assert np.allclose(L.make_calib(CENTRE, 1.0, 90), np.loadtxt(path))


def test_calib_shapes_and_errors(tmp_path):
    full = np.loadtxt(io_text(HAND_CALIB))
    P = L.parse_calib(full)
    assert np.allclose(L.parse_calib(P), P) and np.allclose(L.parse_calib(P[:3]), P)
    comma = tmp_path / "c.txt"
    comma.write_text("\n".join(",".join(str(x) for x in row) for row in P))
    assert np.allclose(L.read_calib(comma), P)
    for bad, words in ((np.ones((5, 4)), "8x4"), (np.eye(2), "8x4"),
                       (np.diag([1.0, 2.0, 1.0, 1.0]), "uniform orthographic"),
                       (np.full((4, 4), np.nan), "non-finite"), (np.zeros((4, 4)), "singular")):
        with pytest.raises(L.CalibError, match=words):
            L.parse_calib(bad)
    with pytest.raises(L.LayoutError, match="calib not found"):
        L.read_calib(tmp_path / "none.txt")
    text = tmp_path / "t.txt"
    text.write_text("1 2 3\nfoo bar baz\n")
    with pytest.raises(L.CalibError):
        L.read_calib(text)


def io_text(text: str):
    import io

    return io.StringIO(text)


def test_ndc_round_trip():
    P = L.parse_calib(L.make_calib([3, 80, 1], 1.8 / 1.65, 240))
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 60
    assert np.allclose(L.from_ndc(L.to_ndc(pts, P), P), pts)


def test_the_layout_writer_renders_what_its_calib_says(tmp_path):
    make_corpus(tmp_path / "d", cases={"good": CORPUS["good"]})
    scan = S.prepare_scan(tmp_path / "d" / "scans" / "good" / "good.obj")
    written = L.write_layout(scan, tmp_path / "views", "good", [0, 120])
    assert [p.name for p, _ in written] == ["000.png", "120.png"]
    assert L.view_angles(tmp_path / "views", "good") == [0, 120]
    for png, txt in written:
        rgba, matte = L.read_render(png)
        assert matte == "the render's alpha" and rgba.shape == (512, 512, 4)
        P = L.read_calib(txt)
        ndc = L.to_ndc(scan.file_vertices * 100.0, P)
        cols = np.flatnonzero((rgba[..., 3] > 0).any(axis=0))
        rows = np.flatnonzero((rgba[..., 3] > 0).any(axis=1))
        # pixel edges of the projected silhouette
        u0, u1 = (ndc[:, 0].min() + 1) * 256, (ndc[:, 0].max() + 1) * 256
        v0, v1 = (1 - ndc[:, 1].max()) * 256, (1 - ndc[:, 1].min()) * 256
        assert abs(cols[0] - u0) < 1.5 and abs(cols[-1] + 1 - u1) < 1.5
        assert abs(rows[0] - v0) < 1.5 and abs(rows[-1] + 1 - v1) < 1.5
        # ICON's framing: a 1.8-m subject spans 1.8 / 1.024 NDC units
        assert np.ptp(ndc[:, 1]) == pytest.approx(1.8 / 1.024, rel=1e-6)


def test_a_render_without_alpha_gets_a_matte_from_its_plain_background(tmp_path):
    from PIL import Image

    rgb = np.zeros((128, 128, 3), np.uint8)
    rgb[20:110, 50:80] = (200, 150, 120)
    Image.fromarray(rgb).save(tmp_path / "000.png")
    rgba, matte = L.read_render(tmp_path / "000.png")
    assert "plain background" in matte and rgba[..., 3].sum() == 255 * 90 * 30
    with pytest.raises(L.LayoutError, match="render not found"):
        L.read_render(tmp_path / "nothing.png")


def ndc_views(data: Path, renders: Path, transform=None):
    """PerfectBuilder views for ICON's layout: the scan (optionally moved, in the evaluation
    frame) in the view's NDC, 256 px per NDC unit (half the 512-px image)."""
    cache = {}

    def views(sid, angle):
        if sid not in cache:
            cache[sid] = S.prepare_scan(data / "scans" / sid / f"{sid}.obj")
        scan = cache[sid]
        v = scan.vertices if transform is None else transform(scan.vertices)
        P = L.read_calib(L.view_files(renders, sid, int(angle))[1])
        return L.to_ndc(scan.to_file(v) * 100.0, P), scan.faces, 256.0
    return views


def test_renders_path_end_to_end_scores_the_scan_itself_as_zero(tmp_path, capsys):
    data = tmp_path / "data"
    make_corpus(data, cases={c: CORPUS[c] for c in ("good", "inward", "empty")})
    renders = tmp_path / "views"
    rc, _ = run_script([data, "--export-icon-layout", renders, "--views", "0,120"], None, capsys)
    assert rc == 10  # the empty scan cannot be rendered
    assert L.view_angles(renders, "inward") == [0, 120]
    out = tmp_path / "out"
    rc, _ = run_script([data, "--renders", renders, "--views", "0,120", "--out", out,
                        "--mc-resolution", "48"], PerfectBuilder(ndc_views(data, renders)),
                       capsys)
    assert rc == 10
    for sid in ("good", "inward"):
        res = json.loads((out / "subjects" / f"{sid}.json").read_text())
        assert res["status"] == "ok"
        for view in ("0", "120"):
            a = res["views"][view]["avatar"]
            assert a["chamfer_ndc100"] < 0.05 and a["chamfer_icon"] < 0.05
            assert a["normal_ndc"] < 0.02 and a["normal"] < 0.02
            assert a["detection"]["matte"] == "the render's alpha"
        assert res["references"]["gt-mc"]["chamfer_ndc100"] < 3.0
    report = (out / "report.md").read_text()
    assert "ICON's own numbers" in report and "renders `" in report
    # a view that is not in the layout is a failed view, named
    rc, _ = run_script([data, "--renders", renders, "--views", "240", "--out", tmp_path / "o2",
                        "--subjects", "good", "--no-references"],
                       PerfectBuilder(ndc_views(data, renders)), capsys)
    res = json.loads((tmp_path / "o2" / "subjects" / "good.json").read_text())
    assert rc == 10 and "calib not found" in res["views"]["240"]["avatar"]["error"]


def test_both_paths_give_the_same_figures_for_the_same_prediction(tmp_path, capsys):
    """The same wrong prediction (the scan 4% too large and 2 cm off, in the evaluation frame)
    through this project's renders and through ICON's layout: the same ICON units, and ICON's
    NDC x 100 at 1 / 1.024 of them."""
    data = tmp_path / "data"
    make_corpus(data, cases={"good": CORPUS["good"]})
    renders = tmp_path / "views"
    run_script([data, "--export-icon-layout", renders, "--views", "0,90"], None, capsys)

    def wrong(v):
        return (v - v.mean(axis=0)) * 1.04 + v.mean(axis=0) + [0.02, -0.01, 0.0]

    from avatar.eval.thuman import rotation_y

    base = own_views(data)

    def own(sid, angle):
        v, f, px = base(sid, angle)
        return wrong(v @ rotation_y(angle)) @ rotation_y(angle).T, f, px

    a_out, b_out = tmp_path / "a", tmp_path / "b"
    run_script([data, "--views", "0,90", "--out", a_out, "--no-references"], PerfectBuilder(own),
               capsys)
    run_script([data, "--renders", renders, "--views", "0,90", "--out", b_out, "--no-references"],
               PerfectBuilder(ndc_views(data, renders, wrong)), capsys)
    a = json.loads((a_out / "subjects" / "good.json").read_text())["views"]
    b = json.loads((b_out / "subjects" / "good.json").read_text())["views"]
    for view in ("0", "90"):
        x, y = a[view]["avatar"], b[view]["avatar"]
        assert x["chamfer_icon"] > 0.5
        for k in ("chamfer_icon", "p2s_icon", "fscore", "stray_5cm", "normal"):
            assert y[k] == pytest.approx(x[k], rel=1e-6, abs=1e-9), k
        assert y["chamfer_ndc100"] == pytest.approx(x["chamfer_icon"] / 1.024, rel=1e-6)
        assert y["p2s_ndc100"] == pytest.approx(x["p2s_icon"] / 1.024, rel=1e-6)
