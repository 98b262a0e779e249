"""Bad input to ``--data`` and ``--calib``: an error saying what was expected and what was found, nothing written."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.base import InputError
from egomotion.data.calibration import read_calibration
from egomotion.data.inputs import open_input
from egomotion.data.rectify import rectification
from inputs_support import make_clip, write_bag, write_opencv_calibration, write_stereo_folder


@pytest.fixture(scope="module")
def clip(sample_root, tmp_path_factory):
    return make_clip(sample_root, tmp_path_factory.mktemp("clip") / "kitti", 3)


def _fails(capsys, tmp_path, data, *flags) -> str:
    out = tmp_path / "never"
    assert main(["run", "--data", str(data), "--out", str(out), "--quiet", *flags]) == 2
    assert not out.exists()  # nothing half-written
    return capsys.readouterr().err


def test_a_folder_of_no_known_layout_says_what_was_expected_and_found(tmp_path, capsys):
    (tmp_path / "pictures").mkdir()
    (tmp_path / "camera.yaml").write_text("a: 1\n")
    err = _fails(capsys, tmp_path, tmp_path)
    assert "is none of the inputs this reads: expected a KITTI odometry root" in err
    assert "a ROS 2 bag folder (metadata.yaml)" in err
    assert "it holds camera.yaml, pictures/" in err


def test_a_stereo_folder_without_calibration_asks_for_it(clip, tmp_path, capsys):
    folder = write_stereo_folder(clip, tmp_path / "cam")
    err = _fails(capsys, tmp_path, folder)
    assert "needs its calibration: --calib FILE" in err and "found none in the folder" in err


def test_an_opencv_calibration_without_T_names_what_it_has(clip, tmp_path, capsys):
    folder = write_stereo_folder(clip, tmp_path / "cam")
    storage = cv2.FileStorage(str(folder / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (("K1", clip.P(False)[:, :3]), ("D1", np.zeros((1, 5))), ("K2", clip.P(False)[:, :3]),
                        ("D2", np.zeros((1, 5))), ("R", np.eye(3))):
        storage.write(name, value)
    storage.release()
    err = _fails(capsys, tmp_path, folder)
    assert "calib.yaml has K1, D1, K2, D2, R but no T" in err


def test_a_calibration_for_another_image_size_is_refused(clip, tmp_path):
    calib = read_calibration([write_opencv_calibration(clip, tmp_path / "calib.yaml")])
    with pytest.raises(InputError, match=r"calibrated for 448x128 images, the frames are 896x256"):
        rectification(calib, (896, 256))


def test_swapped_cameras_are_said_to_be_swapped(clip, tmp_path):
    path = write_opencv_calibration(clip, tmp_path / "calib.yaml")
    text = path.read_text()
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    P1, P2 = storage.getNode("P1").mat(), storage.getNode("P2").mat()
    storage.release()
    swapped = cv2.FileStorage(str(tmp_path / "swapped.yaml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (("M1", P1[:, :3]), ("D1", np.zeros(5)), ("M2", P1[:, :3]), ("D2", np.zeros(5)),
                        ("R1", np.eye(3)), ("R2", np.eye(3)), ("P1", P2), ("P2", P1)):
        swapped.write(name, value)
    swapped.release()
    assert "P1" in text
    with pytest.raises(InputError, match=r"right camera is not to the right of the left .*swapped"):
        rectification(read_calibration([tmp_path / "swapped.yaml"]), (448, 128))


def test_one_camera_info_file_asks_for_the_pair(tmp_path):
    (tmp_path / "left.yaml").write_text("image_width: 448\nimage_height: 128\ncamera_matrix: {rows: 3, cols: 3, "
                                        "data: [1, 0, 1, 0, 1, 1, 0, 0, 1]}\n")
    with pytest.raises(InputError, match="one camera_info file: give the left's and the right's"):
        read_calibration([tmp_path / "left.yaml"])


def test_flags_that_do_not_apply_are_refused(clip, tmp_path, capsys):
    bag = write_bag(clip, tmp_path / "bag", "sqlite3")
    err = _fails(capsys, tmp_path, bag, "--sequence", "00")
    assert "--sequence does not apply to" in err and "which is a ROS bag" in err
    err = _fails(capsys, tmp_path, clip.root, "--left-topic", "/a")
    assert "--left-topic does not apply" in err and "a KITTI odometry root" in err


def test_a_kitti_root_with_several_sequences_needs_sequence(clip, tmp_path, capsys):
    root = tmp_path / "kitti"
    shutil.copytree(clip.root, root)
    shutil.copytree(root / "sequences" / "00", root / "sequences" / "01")
    err = _fails(capsys, tmp_path, root)
    assert "holds 2 sequences (00, 01): pick one with --sequence" in err
    assert len(open_input(root, "01")) == 3
    assert open_input(root / "sequences" / "01").sequence == "01"  # a sequence folder itself


def test_a_corrupt_bag_is_named(tmp_path, capsys):
    (tmp_path / "broken.bag").write_bytes(b"#ROSBAG V2.0\nnot really")
    err = _fails(capsys, tmp_path, tmp_path / "broken.bag")
    assert "broken.bag: not a readable ROS bag" in err


def test_a_bag_confined_to_a_folder_refuses_a_storage_file_linked_out_of_it(clip, tmp_path):
    from egomotion.data.kitti import OutsideRootError

    root = tmp_path / "root"
    bag = write_bag(clip, root / "bag", "sqlite3")
    assert len(open_input(bag, confine_to=root)) == 3
    storage = next(bag.glob("*.db3"))
    outside = tmp_path / "elsewhere.db3"
    storage.rename(outside)
    storage.symlink_to(outside)
    with pytest.raises(OutsideRootError, match="links outside the data root"):
        open_input(bag, confine_to=root)
