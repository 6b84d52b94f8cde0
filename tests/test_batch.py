"""Batch processing: inputs, manifest, resume, isolation of bad photos and dead workers."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import avatar
from avatar.batch import BatchError, ItemResult, collect_inputs, read_manifest, run
from avatar.batch.manifest import Manifest
from avatar.config import PRESETS, config_from_dict, preset
from avatar.errors import OutputExistsError

SAMPLE = Path(avatar.__file__).parent / "data" / "samples" / "ryota.png"
FAST = dataclasses.replace(preset("fast"), render=dataclasses.replace(preset("fast").render,
                                                                      enabled=False))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    import skimage.data

    d = tmp_path_factory.mktemp("photos")
    (d / "people").mkdir()
    Image.open(SAMPLE).save(d / "people" / "ryota.png")
    Image.fromarray(skimage.data.astronaut()).save(d / "people" / "astronaut.jpg")
    Image.fromarray(skimage.data.coffee()).save(d / "coffee.png")  # no person
    (d / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    (d / "empty.png").write_bytes(b"")
    (d / "notes.txt.bak").write_text("not an image, not listed")
    return d


def test_collect_inputs_names_are_unique_and_safe(tmp_path):
    for rel in ("a/photo.jpg", "b/photo.jpg", "a/photo.png", "c/we ird$name!.JPG", "c/skip.gif"):
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    listing = tmp_path / "list.txt"
    listing.write_text("# photos\na/photo.jpg\n\n" + str(tmp_path / "b" / "photo.jpg") + "\n")
    items = collect_inputs([tmp_path, listing])
    keys = [i.key for i in items]
    assert len(items) == 4  # the gif is skipped, listed duplicates collapse
    assert len(set(keys)) == 4
    assert all("/" not in k and not k.startswith(".") for k in keys)
    assert {"a__photo_jpg", "a__photo_png", "b__photo"} <= set(keys)
    assert any(k.startswith("c__we_ird_name") for k in keys)
    with pytest.raises(BatchError, match="does not exist"):
        collect_inputs([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="no photos found"):
        collect_inputs([tmp_path / "empty"])


def test_manifest_survives_a_torn_last_line(tmp_path):
    path = tmp_path / "manifest.jsonl"
    path.write_text(json.dumps({"key": "a", "status": "ok"}) + "\n" + '{"key": "b", "sta')
    assert set(read_manifest(path)) == {"a"}
    m = Manifest(path, "cfg")
    m.append(ItemResult(key="c", source="c.jpg", sha256="0", status="failed", error_type="X"))
    m.close()
    records = read_manifest(path)
    assert set(records) == {"a", "c"} and records["c"]["config_sha256"] == "cfg"


def test_config_round_trips_through_its_dict():
    for cfg in PRESETS.values():
        assert config_from_dict(cfg.to_dict()) == cfg


@pytest.fixture(scope="module")
def first_batch(photos, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    summary = run([photos], out, FAST, workers=2)
    return summary, out


def test_batch_records_every_item_and_goes_on(first_batch):
    summary, out = first_batch
    assert (summary.total, summary.ok, summary.failed) == (5, 2, 3)
    assert summary.exit_code == 10
    records = read_manifest(out / "manifest.jsonl")
    assert len((out / "manifest.jsonl").read_text().splitlines()) == 5
    by_key = {k: r for k, r in records.items()}
    assert by_key["people__ryota"]["status"] == "ok"
    assert by_key["coffee"]["error_type"] == "DetectionError"
    assert by_key["broken"]["error_type"] == "InputError"
    assert by_key["empty"]["error_type"] == "InputError" and "empty" in by_key["empty"]["error"]
    for r in records.values():
        assert len(r["sha256"]) == 64 and r["config_sha256"]
        for name in r["outputs"]:
            assert (out / name).is_file()
    assert (out / "people__ryota.glb").is_file() and (out / "people__astronaut.report.json").is_file()
    assert not list(out.rglob("*.part"))
    assert "DetectionError: 1" in summary.table()
    # Every ok photo has its offline report; the gallery lists all five with their status.
    assert (out / "people__ryota.html").is_file()
    assert "people__ryota.html" in by_key["people__ryota"]["outputs"]
    page = (out / "index.html").read_text()
    assert summary.gallery == out / "index.html"
    for key in by_key:
        assert key in page
    assert "5 photos" in page and "2 ok" in page and "3 failed" in page
    assert 'href="people__ryota.html"' in page and "DetectionError" in page


def test_rerun_needs_resume_or_force(first_batch, photos):
    _, out = first_batch
    with pytest.raises(OutputExistsError, match="--resume"):
        run([photos], out, FAST, workers=1)


def test_resume_skips_final_items_and_redoes_a_changed_photo(first_batch, photos, tmp_path):
    _, out = first_batch
    again = run([photos], out, FAST, workers=1, resume=True)
    assert again.skipped == 5 and again.ok == 0 and again.failed == 0
    # The three known failures are skipped, not forgotten: the exit code speaks for the whole
    # manifest, and the summary says how many were skipped as failures.
    assert again.skipped_failed == 3 and again.exit_code == 10
    assert "3 known failures" in again.table()
    retried = run([photos], out, FAST, workers=1, resume=True, retry_failed=True)
    assert (retried.skipped, retried.failed, retried.skipped_failed) == (2, 3, 0)
    assert retried.exit_code == 10
    before = _sha(out / "people__ryota.glb")
    img = np.array(Image.open(photos / "people" / "ryota.png"))
    img[0, 0] = 255 - img[0, 0]
    Image.fromarray(img).save(photos / "people" / "ryota.png")  # a changed photo
    changed = run([photos], out, FAST, workers=1, resume=True)
    assert changed.ok == 1 and changed.skipped == 4
    assert [r.key for r in changed.results if r.status == "ok"] == ["people__ryota"]
    assert (out / "people__ryota.glb").is_file() and _sha(out / "people__ryota.glb") != before
    other = dataclasses.replace(FAST, fit=dataclasses.replace(FAST.fit, iterations_full=30))
    reconfigured = run([photos / "people"], out, other, workers=2, resume=True)
    assert reconfigured.ok == 2  # a changed config redoes the items


def test_a_dead_worker_is_a_failed_item_and_the_batch_goes_on(photos, tmp_path):
    killed = []

    def killer():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            kids = [p for p in multiprocessing.active_children() if p.name.startswith("avatar-worker")]
            if kids:
                time.sleep(4.0)  # let it load and start an item
                os.kill(kids[0].pid, signal.SIGKILL)
                killed.append(kids[0].pid)
            time.sleep(0.05)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    summary = run([photos / "people", photos / "coffee.png"], tmp_path / "out", FAST, workers=1)
    thread.join()
    assert killed
    crashed = [r for r in summary.results if r.error_type == "WorkerCrashed"]
    assert len(crashed) == 1 and "signal 9" in crashed[0].error
    assert summary.total == 3 and summary.ok + summary.failed == 3
    assert summary.ok >= 1  # the items after the crash were built by a new worker
    # A crash is retried by --resume.
    again = run([photos / "people", photos / "coffee.png"], tmp_path / "out", FAST, workers=1,
                resume=True)
    assert {r.key for r in again.results if r.status == "ok"} == {crashed[0].key}


def test_per_item_time_limit(photos, tmp_path):
    summary = run([photos / "people" / "ryota.png"], tmp_path / "out", FAST, workers=1,
                  timeout_s=0.5)
    assert summary.failed == 1 and summary.results[0].error_type == "Timeout"
    assert not any((tmp_path / "out").glob("*.glb"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """A local Ray head on 127.0.0.1, started for these tests and stopped after them."""
    import shutil
    import subprocess
    import sys

    # Single-node mode keeps Ray on the loopback interface (read when ray is imported).
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ["RAY_AUTH_MODE"] = "disabled"  # a throw-away head on the loopback interface
    pytest.importorskip("ray", reason="pip install 'avatar[distributed]' for the Ray engine")
    ray_bin = Path(sys.executable).parent / "ray"
    port = _free_port()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    tmp = tmp_path_factory.mktemp("ray")
    start = [str(ray_bin), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
             "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
             f"--temp-dir={tmp}"]
    subprocess.run(start, check=True, capture_output=True, env=env, timeout=180)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], capture_output=True, env=env,
                       timeout=120)
        shutil.rmtree(tmp, ignore_errors=True)


def test_ray_engine_gives_the_same_outputs_as_local(photos, first_batch, ray_head, tmp_path):
    _, local_out = first_batch
    inputs = [photos / "people" / "astronaut.jpg", photos / "coffee.png", photos / "broken.jpg"]
    summary = run(inputs, tmp_path / "ray", FAST, workers=2, engine="ray", address=ray_head)
    assert (summary.ok, summary.failed) == (1, 2)
    records = read_manifest(tmp_path / "ray" / "manifest.jsonl")
    assert records["coffee"]["error_type"] == "DetectionError"
    assert records["broken"]["error_type"] == "InputError"
    assert str(photos / "broken.jpg") in records["broken"]["error"]  # not the temporary copy
    assert records["people__astronaut"]["worker"].startswith("ray-")
    # Ray names items from the same folder root differently only if the inputs differ: compare
    # the avatar itself.
    ray_glb = tmp_path / "ray" / f"{records['people__astronaut']['key']}.glb"
    assert _sha(ray_glb) == _sha(local_out / "people__astronaut.glb")
