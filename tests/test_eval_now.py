"""NoW's layout (avatar.eval.now) and ``scripts/evaluate_faces.py --now``: a tiny NoW-layout
folder made from synthetic heads reproduces the synthetic evaluation's numbers for the same
heads (the prediction injected: the true head without its detail, the ``gt-coarse``
reference, so that no avatar is built)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from avatar.eval import now as N
from script_loader import load_script

PP = """<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DateTime time="16:00:00" date="2019-01-01"/>
  <User name="annotator"/>
  <DataFileName name="scan.obj"/>
  <templateName name=""/>
 </DocumentData>
 <point y="1.5" x="-40.0" active="1" z="10" name="1"/>
 <point y="1.0" x="-15.0" active="1" z="12" name="2"/>
 <point y="1.0" x="15.0" active="1" z="12" name="3"/>
 <point y="1.5" x="40.0" active="1" z="10" name="4"/>
 <point y="-40.0" x="0.0" active="1" z="30" name="5"/>
 <point y="-60.0" x="-25.0" active="1" z="15" name="6"/>
 <point y="-60.0" x="25.0" active="1" z="15" name="7"/>
 <point y="0" x="0" active="0" z="0" name="unused"/>
</PickedPoints>
"""


def test_read_pp_of_a_meshlab_file(tmp_path):
    (tmp_path / "a.pp").write_text(PP)
    pts = N.read_pp(tmp_path / "a.pp")
    assert pts.shape == (7, 3) and pts[0].tolist() == [-40.0, 1.5, 10.0]
    assert N.read_landmarks(tmp_path / "a.pp")[4].tolist() == pytest.approx([0, -0.04, 0.03])
    N.write_pp(tmp_path / "b.pp", pts)
    assert np.allclose(N.read_pp(tmp_path / "b.pp"), pts)
    (tmp_path / "bad.pp").write_text("<PickedPoints><point x='1'/></PickedPoints>")
    with pytest.raises(N.NowError, match="numeric"):
        N.read_pp(tmp_path / "bad.pp")
    (tmp_path / "six.txt").write_text("1 2 3\n" * 6)
    with pytest.raises(N.NowError, match="7 landmarks"):
        N.read_landmarks(tmp_path / "six.txt")
    with pytest.raises(N.NowError, match="not found"):
        N.read_pp(tmp_path / "none.pp")


def test_now_items_find_photos_scans_and_landmarks_or_say_what_is_missing(tmp_path):
    root = tmp_path
    for subject in ("S1", "S2"):
        (root / "scans" / subject).mkdir(parents=True)
        (root / "scans" / subject / f"{subject}.obj").write_text("v 0 0 0\n")
    (root / "scans_lmks_onlypp" / "S1").mkdir(parents=True)
    (root / "scans_lmks_onlypp" / "S1" / "S1.pp").write_text(PP)
    photo = root / N.PICTURES / "S1" / "selfie" / "IMG_1.jpg"
    photo.parent.mkdir(parents=True)
    photo.write_bytes(b"x")
    (root / "imagepathsvalidation.txt").write_text(
        "S1/selfie/IMG_1.jpg\nS1/selfie/IMG_2.jpg\nS2/multiview_neutral/IMG_3.jpg\nbad\n")
    items = N.now_items(root)
    assert isinstance(items[0], N.NowItem) and items[0].image == photo
    assert items[0].challenge == "selfie" and items[0].file_id == "S1__selfie__IMG_1"
    assert "photo not found" in str(items[1])
    assert isinstance(items[2], N.NowError) and "S2/multiview_neutral/IMG_3" in str(items[2])
    assert "expected <subject>/<challenge>/<photo>" in str(items[3])
    with pytest.raises(N.NowError, match="imagepathsvalidation.txt"):
        N.now_items(tmp_path / "nowhere")


SEEDS = (900100, 900101)


def _rgb_key(rgb) -> str:
    return hashlib.sha256(np.ascontiguousarray(rgb).tobytes()).hexdigest()


def test_now_layout_reproduces_the_synthetic_evaluation(tmp_path, capsys):
    """Synthetic heads scored as ``gt-coarse`` by the synthetic evaluation, written in NoW's
    layout (mm, .pp landmarks, PNG photos), then read back by ``--now`` with the same true
    coarse head injected as the prediction: the same numbers."""
    from avatar.stages.io import load_image
    from avatar.synth.heads import head_mesh, load_head_model, sample_head

    layout, synth_out, now_out = tmp_path / "now", tmp_path / "synth", tmp_path / "nowout"
    mod = load_script("evaluate_faces")
    rc = mod.main(["2", "--seed", str(SEEDS[0]), "--methods", "gt-coarse", "--levels", "1",
                   "--scan-points", "0", "--save-now", str(layout), "--out", str(synth_out)])
    assert rc == 0
    lines = (layout / "imagepathsvalidation.txt").read_text().split()
    assert len(lines) == 2 and all(x.startswith("synthetic_9001") for x in lines)

    model = load_head_model()
    truth = {}
    for seed in SEEDS:
        head = head_mesh(sample_head(seed), model, levels=1)
        line = next(x for x in lines if f"/{seed}.png" in x)
        rgb = load_image(layout / N.PICTURES / line).rgb
        truth[_rgb_key(rgb)] = (head.base_vertices.astype(np.float64), head.faces,
                                head.base_vertices[head.landmark_vertices].astype(np.float64))

    def fake_predictions(rgb, config, methods, lm_body):
        v, f, lm = truth[_rgb_key(rgb)]
        yield "avatar", v, f, lm, {"seconds": 0.0}

    mod = load_script("evaluate_faces")
    mod._predictions = fake_predictions
    mod._face_predictions = lambda *a: iter(())
    rc = mod.main(["--now", str(layout), "--now-crop", "sphere", "--methods", "avatar",
                   "--out", str(now_out)])
    assert rc == 0
    capsys.readouterr()
    for seed in SEEDS:
        want = json.loads((synth_out / "heads" / f"{seed}.json").read_text())
        want = want["methods"]["gt-coarse"]
        got_path = next((now_out / "heads").glob(f"*{seed}.json"))
        got = json.loads(got_path.read_text())["methods"]["avatar"]
        assert got["n_points"] == want["n_points"]
        for k in ("median_mm", "mean_mm", "std_mm"):
            assert got[k] == pytest.approx(want[k], rel=1e-4, abs=1e-4), k
    a = json.loads((synth_out / "summary.json").read_text())["table"]["gt-coarse"]
    b = json.loads((now_out / "summary.json").read_text())["table"]["avatar"]
    for k in ("median_mm", "mean_mm", "std_mm"):
        assert b[k] == pytest.approx(a[k], rel=1e-3, abs=1e-3)
    report = (now_out / "report.md").read_text()
    assert "Per NoW challenge" in report
    # a rerun with the same options resumes (with another crop, below, it redoes)
    assert mod.main(["--now", str(layout), "--now-crop", "sphere", "--methods", "avatar",
                     "--out", str(now_out)]) == 0
    assert "2 heads, 2 already done, 0 to go" in capsys.readouterr().out

    # NoW's own crop (its sphere from the landmarks) measures a different part of the face
    mod2 = load_script("evaluate_faces")
    mod2._predictions = fake_predictions
    mod2._face_predictions = lambda *a: iter(())
    assert mod2.main(["--now", str(layout), "--methods", "avatar", "--out", str(now_out)]) == 0
    assert "2 heads, 0 already done, 2 to go" in capsys.readouterr().out  # other options
    res = json.loads(next((now_out / "heads").glob("*.json")).read_text())
    assert res["crop"]["mode"] == "now" and 0.05 < res["crop"]["radius_m"] < 0.15
    assert res["methods"]["avatar"]["median_mm"] < 1.0  # the coarse head: detail only


def test_now_rows_fail_one_at_a_time(tmp_path, capsys):
    (tmp_path / "imagepathsvalidation.txt").write_text("S1/selfie/IMG_1.jpg\n")
    mod = load_script("evaluate_faces")
    rc = mod.main(["--now", str(tmp_path), "--methods", "avatar", "--out", str(tmp_path / "o")])
    out = capsys.readouterr()
    assert rc == 10 and "Traceback" not in out.out + out.err
    heads = list((tmp_path / "o" / "heads").glob("*.json"))
    assert [h.name for h in heads] == ["S1__selfie__IMG_1.json"]
    res = json.loads(heads[0].read_text())
    assert "photo not found" in res["methods"]["avatar"]["error"]
    assert res["key"] == "S1/selfie/IMG_1"
    # a row failed for a missing file is redone on a rerun (the file may be there by then)
    rc = mod.main(["--now", str(tmp_path), "--methods", "avatar", "--out", str(tmp_path / "o")])
    assert rc == 10 and "1 heads, 0 already done, 1 to go" in capsys.readouterr().out
    rc = mod.main(["--now", str(tmp_path / "none"), "--out", str(tmp_path / "o2")])
    assert rc == 2 and "imagepathsvalidation.txt" in capsys.readouterr().err
    # the references need the synthetic truth: named, and nothing left is a usage error
    rc = mod.main(["--now", str(tmp_path), "--methods", "gt-coarse", "--out", str(tmp_path / "o3")])
    err = capsys.readouterr().err
    assert rc == 2 and "gt-coarse need the synthetic truth" in err and "no photo-based" in err
