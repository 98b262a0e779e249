"""``egomotion run --mcap``: run.mcap read back with the ``mcap`` library has every channel with one message per
pair, the poses of poses.txt, the ground truth, the input's clock; a failed recording leaves no file; the layout
in docs/ shows the channels."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from egomotion.data.kitti import open_kitti_sequence
from egomotion.foxglove import channels as ch
from egomotion.foxglove.layout import layout, layout_json
from egomotion.data.sequence import frame_times
from egomotion.foxglove.recording import McapRecording, RecordingError
from egomotion.motion import Motion
from egomotion.pipeline import rebased_ground_truth
from egomotion.poses import read_kitti_poses
from foxglove_support import message_class

REPO = Path(__file__).resolve().parents[2]
FRAMES = 5


def read_mcap(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, object]]]]:
    """(topic -> schema name, topic -> [(log time ns, decoded message)] in log-time order)."""
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        classes: dict[int, object] = {}
        messages: dict[str, list] = defaultdict(list)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.id not in classes:
                classes[schema.id] = message_class(schema.name, schema.data)
            messages[channel.topic].append((message.log_time, classes[schema.id].FromString(message.data)))
    return schemas, messages


def position(pose_msg) -> np.ndarray:
    return np.array([pose_msg.position.x, pose_msg.position.y, pose_msg.position.z])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, sample_root):
    out = tmp_path_factory.mktemp("run-mcap")
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "egomotion", "run", "--data", str(sample_root), "--sequence", "06",
                           "--mcap", "--out", str(out), "--max-frames", str(FRAMES), "--size", "448x128",
                           "--processes", "2", "--quiet"], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    return out, proc.stderr


def test_run_mcap_has_every_channel_with_one_message_per_pair(recorded):
    out, stderr = recorded
    assert not (out / "run.mcap.partial").exists()
    schemas, messages = read_mcap(out / "run.mcap")
    assert schemas == {
        "/camera/left": "foxglove.CompressedImage", "/egomotion/inliers": "foxglove.CompressedImage",
        "/egomotion/depth": "foxglove.RawImage", "/egomotion/pose": "foxglove.PoseInFrame",
        "/egomotion/path": "foxglove.PosesInFrame", "/egomotion/ground_truth": "foxglove.PosesInFrame",
        "/tf": "foxglove.FrameTransforms"}
    assert set(messages) == set(ch.topics(ground_truth=True))
    assert {topic: len(v) for topic, v in messages.items()} == {topic: FRAMES - 1 for topic in schemas}
    # no times.txt in the sample: frame index at 10 Hz, the pair stamped with its second frame
    for topic, items in messages.items():
        assert [t for t, _ in items] == [k * 100_000_000 for k in range(1, FRAMES)], topic
    assert "one process" in stderr  # --processes 2 with --mcap: said, not silent


def test_run_mcap_poses_are_those_of_poses_txt_and_the_ground_truth(recorded, sample_root):
    out, _ = recorded
    _, messages = read_mcap(out / "run.mcap")
    poses = read_kitti_poses(out / "poses.txt")
    truth = rebased_ground_truth(open_kitti_sequence(sample_root, "06").truncated(FRAMES))
    for k, (_, msg) in enumerate(messages["/egomotion/pose"], start=1):
        assert msg.frame_id == "odom"
        np.testing.assert_allclose(position(msg.pose), poses[k][:3, 3], atol=1e-9)
        q = msg.pose.orientation
        from scipy.spatial.transform import Rotation

        np.testing.assert_allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), poses[k][:3, :3], atol=1e-6)
    for k, (_, msg) in enumerate(messages["/egomotion/path"], start=1):
        assert len(msg.poses) == k + 1  # the path so far: frame 0 .. k
        np.testing.assert_allclose([position(p) for p in msg.poses], poses[:k + 1, :3, 3], atol=1e-9)
    _, last_truth = messages["/egomotion/ground_truth"][-1]
    np.testing.assert_allclose([position(p) for p in last_truth.poses], truth[:, :3, 3], atol=1e-9)
    _, last_tf = messages["/tf"][-1]
    links = {(t.parent_frame_id, t.child_frame_id): t for t in last_tf.transforms}
    assert set(links) == {("world", "odom"), ("odom", "camera")}
    np.testing.assert_allclose([links["odom", "camera"].translation.x, links["odom", "camera"].translation.y,
                                links["odom", "camera"].translation.z], poses[-1][:3, 3], atol=1e-9)


def test_run_mcap_images_are_the_left_frames_the_overlay_and_metric_depth(recorded, sample_root):
    out, _ = recorded
    _, messages = read_mcap(out / "run.mcap")
    sequence = open_kitti_sequence(sample_root, "06")
    _, left = messages["/camera/left"][0]
    assert left.format == "jpeg" and left.frame_id == "camera"
    decoded = cv2.imdecode(np.frombuffer(left.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    first = sequence.frame(0, right=False).left
    assert decoded.shape == first.shape
    assert np.abs(decoded.astype(int) - first).mean() < 3  # the pair's first frame, JPEG-close
    _, overlay = messages["/egomotion/inliers"][0]
    tinted = cv2.imdecode(np.frombuffer(overlay.data, np.uint8), cv2.IMREAD_COLOR)
    assert tinted.shape == (128, 448, 3)  # at the mask's size, the processing size
    assert (tinted[..., 1].astype(int) - tinted[..., 2]).max() > 50  # inliers are green
    _, depth = messages["/egomotion/depth"][0]
    assert (depth.width, depth.height, depth.encoding, depth.step) == (448, 128, "32FC1", 448 * 4)
    metres = np.frombuffer(depth.data, "<f4").reshape(128, 448)
    valid = metres[metres > 0]
    assert valid.size > 0.3 * metres.size and 2.0 < np.median(valid) < 60.0  # a street scene, in metres


def _motion(z: float, shape=(4, 6)) -> Motion:
    pose = np.eye(4)
    pose[2, 3] = z
    return Motion(status="ok", pose=pose, v=np.array([0.0, 0.0, z]), w=np.zeros(3),
                  inlier_mask=np.ones(shape, bool), depth=np.full(shape, 10.0, np.float32), inlier_ratio=1.0)


def test_pairs_out_of_order_are_recorded_in_order_and_timed_by_times_txt(tmp_path, sample_root):
    root = tmp_path / "kitti"
    seq_dir = root / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq_dir / cam).mkdir(parents=True)
        for i in range(4):
            name = f"{i:06d}.png"
            (seq_dir / cam / name).symlink_to(sample_root / "sequences" / "06" / cam / name)
    (seq_dir / "calib.txt").symlink_to(sample_root / "sequences" / "06" / "calib.txt")
    times = [0.0, 0.103, 0.207, 0.311]
    (seq_dir / "times.txt").write_text("".join(f"{t:e}\n" for t in times))
    sequence = open_kitti_sequence(root, "06")
    assert frame_times(sequence) == times
    recording = McapRecording(tmp_path / "out" / "run.mcap", sequence)
    for pair in (2, 0, 1):  # as a Ray run's chunks may finish
        recording.add(pair, _motion(pair + 1.0))
    with pytest.raises(RecordingError, match="twice"):
        recording.add(1, _motion(9.0))
    recording.close()
    _, messages = read_mcap(tmp_path / "out" / "run.mcap")
    assert [t for t, _ in messages["/egomotion/pose"]] == [round(t * 1e9) for t in times[1:]]
    assert [position(m.pose)[2] for _, m in messages["/egomotion/pose"]] == [1.0, 3.0, 6.0]  # chained in order
    assert "/egomotion/ground_truth" not in messages  # no poses/06.txt here


def test_a_failed_or_incomplete_recording_leaves_no_file(tmp_path, sample_root):
    sequence = open_kitti_sequence(sample_root, "06").truncated(4)
    target = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError, match="estimation failed"):
        with McapRecording(target, sequence) as recording:
            recording.add(0, _motion(1.0))
            raise RuntimeError("estimation failed")
    assert not target.exists() and not (tmp_path / "run.mcap.partial").exists()
    recording = McapRecording(target, sequence)
    recording.add(0, _motion(1.0))
    recording.add(2, _motion(1.0))
    with pytest.raises(RecordingError, match="only 1 of 3 pairs came in order.*first missing: 1"):
        recording.close()
    assert not target.exists() and not (tmp_path / "run.mcap.partial").exists()


def test_path_history_is_bounded_and_keeps_the_start_and_the_latest_pose():
    history = ch.PathHistory(max_poses=100)
    poses = [np.full((4, 4), float(k)) for k in range(10_000)]
    for pose in poses:
        history.add(pose)
    kept = history.poses()
    assert len(kept) <= 100 and kept[0] is poses[0] and kept[-1] is poses[-1]
    steps = np.diff([p[0, 0] for p in kept[:-1]])
    assert len(set(steps)) == 1 and steps[0] == history.stride  # evenly thinned
    with pytest.raises(ValueError, match="at least 2"):
        ch.PathHistory(max_poses=1)


def test_the_layout_in_docs_is_generated_and_shows_every_channel():
    path = REPO / "docs" / "foxglove-layout.json"
    assert path.read_text() == layout_json(), "run: python -m egomotion.foxglove.layout docs/foxglove-layout.json"
    configs = layout()["configById"]
    shown = {cfg["imageMode"]["imageTopic"] for key, cfg in configs.items() if key.startswith("Image!")}
    shown |= set(configs["3D!egomotion"]["topics"])
    assert shown == set(ch.topics(ground_truth=True)) - {ch.TF_TOPIC}  # /tf places them all in the 3D view

    def panels(node) -> set[str]:
        return {node} if isinstance(node, str) else panels(node["first"]) | panels(node["second"])

    assert panels(layout()["layout"]) == set(configs)
    json.loads(path.read_text())
