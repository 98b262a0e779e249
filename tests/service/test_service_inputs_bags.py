"""Jobs on the inputs ``egomotion run --data PATH`` reads without flags, over real HTTP against ``python -m
service``: a ROS 2 bag, a ROS 1 ``.bag`` and a EuRoC folder under the data root (written with rosbags' writers from
the bundled sample), path jobs and uploads (``egomotion submit``), beside a KITTI job as it ever was."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from egomotion.cli import main as egomotion_main
from egomotion.poses import read_kitti_poses, read_tum_poses
from inputs_support import CLIP_FRAMES, make_clip, run, write_bag, write_euroc
from service_harness import USER_KEY, ServiceProcess, sign_in, wait_job

OPTIONS = {"size": "448x128"}  # what inputs_support.run gives `egomotion run`: the same estimator


@pytest.fixture(scope="module")
def data(sample_root, tmp_path_factory) -> dict[str, Path]:
    """A data root holding the clip as a KITTI root, a ROS 2 bag, a ROS 1 bag and a EuRoC folder, a link to a bag
    outside it; and that bag outside it."""
    base = tmp_path_factory.mktemp("inputs")
    root = base / "data"
    clip = make_clip(sample_root, root / "kitti", CLIP_FRAMES)
    (root / "bags").mkdir()
    paths = {"root": root, "kitti": clip.root, "bag": write_bag(clip, root / "bags" / "drive", "sqlite3"),
             "ros1": write_bag(clip, root / "bags" / "clip.bag", "ros1"), "euroc": write_euroc(clip, root / "euroc"),
             "outside": write_bag(clip, base / "elsewhere", "mcap"),
             "dropped": write_bag(clip, root / "dropped", "mcap", skip_right=(3,)),  # 1 of 8: too many
             "gappy": write_bag(make_clip(sample_root, base / "long", 24), root / "gappy", "mcap", skip_right=(11,))}
    (root / "bags" / "linked").symlink_to(paths["outside"], target_is_directory=True)
    return paths


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory) -> dict[str, Path]:
    """``egomotion run --data PATH --size 448x128 --out DIR`` on the bag and on the KITTI root."""
    outs = {}
    for name in ("bag", "kitti"):
        outs[name] = tmp_path_factory.mktemp(f"run_{name}")
        assert run(data[name], outs[name]) == 0
    return outs


@pytest.fixture(scope="module")
def server(tmp_path_factory, data):
    with ServiceProcess(tmp_path_factory.mktemp("service"), env={"EGOMOTION_DATA_ROOT": str(data["root"])}) as s:
        yield s


@pytest.fixture()
def client(server):
    with server.client(USER_KEY) as c:
        yield c


def _poses(client, job_id: str) -> tuple[np.ndarray, str]:
    text = client.get(f"/v1/jobs/{job_id}/poses").text
    rows = np.array([[float(v) for v in line.split()] for line in text.splitlines() if line.strip()])
    return rows, client.get(f"/v1/jobs/{job_id}/poses.tum").text


def test_a_path_job_on_a_ros2_bag_gives_the_poses_of_egomotion_run(client, runs):
    created = client.post("/v1/jobs", json={"path": "bags/drive", "options": OPTIONS})
    assert created.status_code == 202, created.text
    assert created.json()["input"] == "bag" and created.json()["sequence"] == "drive"
    job = wait_job(client, created.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["frames_total"] == CLIP_FRAMES - 1 and job["input"] == "bag"
    assert {"poses.txt", "poses.tum", "run.mcap"} <= set(job["results"]["files"])
    assert job["results"]["warnings"] == []  # every frame paired, rows aligned
    poses, tum = _poses(client, job["id"])
    np.testing.assert_array_equal(poses.reshape(-1, 3, 4), read_kitti_poses(runs["bag"] / "poses.txt")[:, :3])
    assert tum == (runs["bag"] / "poses.tum").read_text()  # stamped on the bag's own clock, as the run's
    listed = {j["id"]: j for j in client.get("/v1/jobs", params={"limit": 100}).json()["items"]}
    assert listed[job["id"]]["input"] == "bag"  # the list says it too


def test_a_job_warns_as_egomotion_run_of_unpaired_frames(server, client):
    created = client.post("/v1/jobs", json={"path": "gappy", "options": {**OPTIONS, "max_frames": 3}})
    assert created.status_code == 202 and created.json()["frames_total"] == 2, created.text
    job = wait_job(client, created.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["results"]["warnings"] == [
        "/stereo/left/image_raw at 10 Hz (24 frames), /stereo/right/image_raw at 10 Hz (23 frames): 1 frames "
        "unpaired (stamps 5 ms apart at most pair up); the unpaired frames are left out"], job["results"]
    with sign_in(server.url, USER_KEY) as browser:
        page = browser.get(f"/ui/jobs/{job['id']}").text
    assert "ROS bag <strong>gappy</strong>" in page and "warning: /stereo/left/image_raw at 10 Hz (24 frames)" in page
    # one frame in eight without a partner is no recording to run on: the reader's words, naming path
    refused = client.post("/v1/jobs", json={"path": "dropped", "options": OPTIONS})
    assert refused.status_code == 422 and refused.json()["field"] == "path", refused.text
    assert "left and right do not pair up by timestamp" in refused.json()["detail"]
    assert "(8 frames), /stereo/right/image_raw at 10 Hz (7 frames): 1 frames unpaired" in refused.json()["detail"]


def test_a_ros1_bag_and_a_euroc_folder_run_as_path_jobs(client, runs):
    ids = {}
    for path, kind in (("bags/clip.bag", "bag"), ("euroc", "euroc")):
        created = client.post("/v1/jobs", json={"path": path, "options": OPTIONS})
        assert created.status_code == 202, created.text
        assert created.json()["input"] == kind
        ids[path] = created.json()["id"]
    for path, job_id in ids.items():
        job = wait_job(client, job_id)
        assert job["state"] == "succeeded", job
        poses, _ = _poses(client, job_id)
        # the same clip: its KITTI-layout run's poses (the EuRoC copy's camera comes from its sensor.yaml)
        np.testing.assert_allclose(poses.reshape(-1, 3, 4), read_kitti_poses(runs["kitti"] / "poses.txt")[:, :3],
                                   atol=1e-6)
    assert client.get(f"/v1/jobs/{ids['euroc']}/metrics").status_code == 200  # its ground truth came along


def test_a_sequence_given_for_a_bag_is_refused_naming_sequence(client, data):
    refused = client.post("/v1/jobs", json={"path": "bags/drive", "sequence": "00", "options": OPTIONS})
    assert refused.status_code == 422, refused.text
    problem = refused.json()
    assert problem["field"] == "sequence" and problem["type"].endswith("sequence-not-applicable")
    assert "sequence does not apply to <data root>/bags/drive, which is a ROS bag" in problem["detail"]
    assert str(data["root"]) not in refused.text and "--" not in problem["detail"]  # no server path, no CLI flag


def test_a_bag_outside_the_data_root_is_refused(client, data):
    for path in ("bags/linked", str(data["outside"]), "../elsewhere", str(next(data["outside"].glob("*.mcap")))):
        refused = client.post("/v1/jobs", json={"path": path, "options": OPTIONS})
        assert refused.status_code == 403, (path, refused.text)
        assert refused.json()["field"] == "path" and refused.json()["type"].endswith("path-outside-data-root")


def test_what_is_no_input_gets_a_422_saying_what_was_expected(client):
    refused = client.post("/v1/jobs", json={"path": "bags", "options": OPTIONS})
    assert refused.status_code == 422 and refused.json()["field"] == "path", refused.text
    detail = refused.json()["detail"]
    assert "none of the inputs this reads: expected a KITTI odometry root" in detail
    assert "a ROS 2 bag folder (metadata.yaml)" in detail and "it holds clip.bag, drive/, linked/" in detail
    missing = client.post("/v1/jobs", json={"path": "bags/nothing.bag", "options": OPTIONS})
    assert missing.status_code == 422 and missing.json()["type"].endswith("path-not-found"), missing.text


def test_a_kitti_job_is_as_it_ever_was(client, runs):
    created = client.post("/v1/jobs", json={"path": "kitti", "sequence": "00", "options": OPTIONS})
    assert created.status_code == 202, created.text
    assert created.json()["input"] == "kitti" and created.json()["sequence"] == "00"
    job = wait_job(client, created.json()["id"])
    assert job["state"] == "succeeded", job
    poses, tum = _poses(client, job["id"])
    np.testing.assert_array_equal(poses.reshape(-1, 3, 4), read_kitti_poses(runs["kitti"] / "poses.txt")[:, :3])
    missing = client.post("/v1/jobs", json={"path": "kitti", "sequence": "07", "options": OPTIONS})
    assert missing.status_code == 422 and missing.json()["field"] == "sequence"
    assert "no sequence '07' under 'kitti'/sequences (it has 00)" in missing.json()["detail"]
    # its one sequence is found without naming it, as `egomotion run --data ROOT` finds it
    alone = client.post("/v1/jobs", json={"path": "kitti", "options": {**OPTIONS, "max_frames": 3}})
    assert alone.status_code == 202 and alone.json()["sequence"] == "00", alone.text
    assert wait_job(client, alone.json()["id"])["state"] == "succeeded"


def test_egomotion_submit_uploads_a_bag_as_it_is(server, data, runs, tmp_path, monkeypatch):
    monkeypatch.setenv("EGOMOTION_API_KEY", USER_KEY)
    out = tmp_path / "submitted"
    assert egomotion_main(["submit", "--server", server.url, "--data", str(data["bag"]), "--size", "448x128",
                           "--out", str(out), "--quiet"]) == 0
    np.testing.assert_array_equal(read_kitti_poses(out / "poses.txt"), read_kitti_poses(runs["bag"] / "poses.txt"))
    _, tum = read_tum_poses(out / "poses.tum")
    np.testing.assert_allclose(tum, read_kitti_poses(runs["bag"] / "poses.txt"), atol=1e-8)
    # a ROS 1 .bag file goes up as the file it is; a sequence named for it is refused before anything is sent
    assert egomotion_main(["submit", "--server", server.url, "--data", str(data["ros1"]), "--size", "448x128",
                           "--out", str(tmp_path / "ros1"), "--quiet", "--max-frames", "3"]) == 0
    assert len(read_kitti_poses(tmp_path / "ros1" / "poses.txt")) == 3
    assert egomotion_main(["submit", "--server", server.url, "--data", str(data["ros1"]), "--sequence", "00",
                           "--out", str(tmp_path / "refused"), "--quiet"]) == 2


def test_an_uploaded_bag_with_a_sequence_gets_a_422_naming_sequence(client, data, tmp_path):
    from clients.http import pack_input

    packed, sequence = pack_input(data["bag"])
    assert sequence is None
    with open(packed, "rb") as handle:
        refused = client.post("/v1/jobs", data={"sequence": "00"}, files={"archive": ("drive.zip", handle)})
    assert refused.status_code == 422 and refused.json()["field"] == "sequence", refused.text
    assert "sequence does not apply to <archive>/drive, which is a ROS bag" in refused.json()["detail"]
    with open(packed, "rb") as handle:
        accepted = client.post("/v1/jobs", data={"options": '{"size": "448x128", "max_frames": 3}'},
                               files={"archive": ("drive.zip", handle)})
    assert accepted.status_code == 202 and accepted.json()["input"] == "bag", accepted.text
    assert wait_job(client, accepted.json()["id"])["state"] == "succeeded"


def test_the_new_job_form_offers_the_bags_and_euroc_folders(server, client):
    with sign_in(server.url, USER_KEY) as browser:
        page = browser.get("/ui/jobs/new").text
    options = dict(re.findall(r'<option value="([^"]*)"([^>]*)>', page))
    assert {"kitti|00", "bags/drive|", "bags/clip.bag|", "euroc|", "bags/linked|"} <= set(options), options
    assert "disabled" not in options["bags/drive|"] and "disabled" not in options["euroc|"]
    assert "disabled" in options["bags/linked|"] and "outside the data root" in options["bags/linked|"]
    assert "bags/drive (ROS bag)" in page and "euroc (EuRoC folder)" in page
    # what the form sends for a bag (no sequence) is a job
    created = client.post("/v1/jobs", json={"path": "euroc", "options": {**OPTIONS, "max_frames": 3}})
    assert created.status_code == 202, created.text
