"""What a job reads and what it answers, over real HTTP against ``python -m service``.

The data root is built per module from the bundled sample: files linked out of it, a corrupt frame, and a
server that keeps no per-frame maps (``save_frames`` false).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from egomotion.cli import main as egomotion_main
from service_harness import FAST, SAMPLE_DATA_ROOT, USER_KEY, ServiceProcess, wait_job

FRAMES = 6


def _copy_sequence(root: Path, name: str, frames: int = FRAMES) -> Path:
    """``root/name/sequences/06`` (+ ``poses/06.txt``): a real copy of the sample's first frames."""
    source = SAMPLE_DATA_ROOT / "kitti"
    seq = root / name / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for i in range(frames):
            shutil.copyfile(source / "sequences" / "06" / cam / f"{i:06d}.png", seq / cam / f"{i:06d}.png")
    shutil.copyfile(source / "sequences" / "06" / "calib.txt", seq / "calib.txt")
    (root / name / "poses").mkdir()
    shutil.copyfile(source / "poses" / "06.txt", root / name / "poses" / "06.txt")
    return seq


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("inputs")
    root, outside = base / "data", base / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_text("top-secret-line 1 2 3\n")
    shutil.copyfile(SAMPLE_DATA_ROOT / "kitti" / "poses" / "06.txt", outside / "06.txt")
    _copy_sequence(root, "good")
    (_copy_sequence(root, "times") / "times.txt").symlink_to(outside / "secret.txt")
    _copy_sequence(root, "truth")
    (root / "truth" / "poses" / "06.txt").unlink()
    (root / "truth" / "poses" / "06.txt").symlink_to(outside / "06.txt")  # valid poses, but not the root's
    corrupt = _copy_sequence(root, "corrupt")
    (corrupt / "image_0" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a PNG")
    _copy_sequence(root, "swapped")
    return root


@pytest.fixture(scope="module")
def server(tmp_path_factory, data_root):
    with ServiceProcess(tmp_path_factory.mktemp("service"),
                        env={"EGOMOTION_DATA_ROOT": str(data_root), "EGOMOTION_SAVE_FRAMES": "false"}) as service:
        yield service


@pytest.fixture()
def client(server):
    with server.client(USER_KEY) as c:
        yield c


def _submit(client, path: str, options: dict | None = None):
    return client.post("/v1/jobs", json={"path": path, "sequence": "06", "options": {**FAST, **(options or {})}})


# ---- item 12: save_frames = false ---------------------------------------------------------------------------
def test_submit_without_saved_frames_writes_what_run_writes(server, client, data_root, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EGOMOTION_API_KEY", USER_KEY)
    flags = ["--size", FAST["size"], "--hypotheses", str(FAST["hypotheses"]), "--quiet"]
    data = ["--data", str(data_root / "good"), "--sequence", "06"]
    assert egomotion_main(["submit", "--server", server.url, *data, "--out", str(tmp_path / "submit"), *flags]) == 0
    assert egomotion_main(["run", *data, "--out", str(tmp_path / "run"), *flags, "--mcap"]) == 0  # as a job records
    written = {p.name for p in (tmp_path / "submit").iterdir()}
    assert written == {p.name for p in (tmp_path / "run").iterdir()} and "poses.txt" in written
    assert (tmp_path / "submit" / "poses.txt").read_text() == (tmp_path / "run" / "poses.txt").read_text()

    job = client.get("/v1/jobs", params={"limit": 1}).json()["items"][0]
    overlays = [n for n in job["results"]["files"] if n.startswith("inliers_")]
    assert overlays and job["results"]["frames"] == []
    for name in overlays:  # the run's own overlays are served as written
        answer = client.get(f"/v1/jobs/{job['id']}/inliers/{int(name[8:-4])}.png")
        assert answer.status_code == 200 and answer.content == (tmp_path / "run" / name).read_bytes()
    other = next(t for t in range(FRAMES) if f"inliers_{t:06d}.png" not in overlays)
    for kind in ("inliers", "depth"):  # a frame the run drew no overlay for: nothing kept, and it says why
        missing = client.get(f"/v1/jobs/{job['id']}/{kind}/{other}.png")
        assert missing.status_code == 404 and "save_frames is false" in missing.json()["detail"]


def test_submit_with_a_wrong_key_names_the_setting(server, data_root, tmp_path, capsys, monkeypatch) -> None:
    """Item 14: the 401 says which setting holds the key."""
    monkeypatch.setenv("EGOMOTION_API_KEY", "not-a-key-of-this-server")
    argv = ["submit", "--server", server.url, "--data", str(data_root / "good"), "--sequence", "06",
            "--out", str(tmp_path / "out"), "--quiet"]
    assert egomotion_main(argv) == 2
    err = capsys.readouterr().err
    assert "401" in err or "unknown API key" in err
    assert "EGOMOTION_API_KEY" in err and "Traceback" not in err


# ---- item 8: every file confined to the data root -------------------------------------------------------------
@pytest.mark.parametrize("path", ["times", "truth"])
def test_files_linked_out_of_the_data_root_are_refused(client, data_root, path: str) -> None:
    answer = _submit(client, path)
    assert answer.status_code == 403, answer.text
    problem = answer.json()
    assert problem["field"] == "path" and problem["type"].endswith("path-outside-data-root")
    assert "links outside the data root" in problem["detail"]
    assert "top-secret" not in answer.text and str(data_root.parent) not in answer.text


def test_a_file_linked_out_after_acceptance_is_refused_when_opened(client, data_root) -> None:
    blocker = _submit(client, "good", {"size": "448x128", "hypotheses": 100}).json()  # holds the one job slot
    victim = _submit(client, "swapped").json()
    assert victim["state"] == "queued"
    frame = data_root / "swapped" / "sequences" / "06" / "image_1" / "000003.png"
    frame.unlink()
    frame.symlink_to(SAMPLE_DATA_ROOT / "kitti" / "sequences" / "06" / "image_1" / "000003.png")  # out of the root
    client.delete(f"/v1/jobs/{blocker['id']}")
    job = wait_job(client, victim["id"])
    assert job["state"] == "failed" and "links outside the data root" in job["error"], job
    assert str(data_root) not in job["error"] and str(SAMPLE_DATA_ROOT) not in job["error"]
    assert "<data root>/swapped/sequences/06/image_1/000003.png" in job["error"]


# ---- item 9: a corrupt frame is bridged over, as `egomotion run` does, and no server path is shown -------------
def test_a_corrupt_frame_is_bridged_over_and_named_without_server_paths(client, data_root) -> None:
    job = wait_job(client, _submit(client, "corrupt").json()["id"])
    assert job["state"] == "succeeded", job
    rows = client.get(f"/v1/jobs/{job['id']}/motion").json()
    assert [r["status"] for r in rows].count("no_estimate") >= 1
    reasons = " ".join(r["reason"] or "" for r in rows)
    assert "frame 2 skipped" in reasons and "sequences/06/image_0/000002.png" in reasons
    assert str(data_root) not in reasons and str(data_root) not in client.get(f"/v1/jobs/{job['id']}").text
    assert len(client.get(f"/v1/jobs/{job['id']}/poses").text.splitlines()) == FRAMES
