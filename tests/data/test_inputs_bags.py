"""ROS bags in: one clip written as a ROS 2 bag (sqlite3 and MCAP storage) and a ROS 1 bag with rosbags' writers
gives the poses of its KITTI-layout run, with ``egomotion run --data BAG --size 448x128 --out DIR`` and nothing
else; topics are found or the error lists them; left and right pair by header stamp, unpaired frames reported."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.data.bags import open_bag
from egomotion.data.base import InputError
from egomotion.data.inputs import open_input
from egomotion.poses import read_kitti_poses, read_tum_poses
from inputs_support import CLIP_FRAMES, STAMP0_NS, make_clip, run, write_bag

FRAMES = CLIP_FRAMES


@pytest.fixture(scope="module")
def kitti_poses(clip_run):
    return read_kitti_poses(clip_run[1] / "poses.txt")


@pytest.mark.parametrize("kind, name", [("sqlite3", "bag_sqlite3"), ("mcap", "bag_mcap"), ("ros1", "clip.bag")])
def test_a_bag_gives_the_poses_of_its_kitti_layout_run(clip, kitti_poses, tmp_path, kind, name):
    bag = write_bag(clip, tmp_path / name, kind)
    out = tmp_path / "out"
    assert run(bag, out) == 0
    np.testing.assert_array_equal(read_kitti_poses(out / "poses.txt"), kitti_poses)
    times, poses = read_tum_poses(out / "poses.tum")  # stamped with the bag's header stamps, in seconds
    np.testing.assert_allclose(times, (STAMP0_NS + 1e8 * np.arange(FRAMES)) / 1e9, atol=1e-6)
    np.testing.assert_allclose(poses, kitti_poses, atol=1e-8)


def test_a_bare_mcap_file_and_compressed_images_are_read(clip, kitti_poses, tmp_path):
    bag = write_bag(clip, tmp_path / "bag", "mcap", compressed=True)
    mcap = next(bag.glob("*.mcap"))
    sequence = open_input(mcap)
    assert sequence.meta["input"] == "mcap" and sequence.meta["left_topic"] == "/stereo/left/image_raw/compressed"
    np.testing.assert_array_equal(sequence.frame(2).left, clip.lefts[2])
    assert run(mcap, tmp_path / "out") == 0
    np.testing.assert_array_equal(read_kitti_poses(tmp_path / "out" / "poses.txt"), kitti_poses)


def test_a_bag_without_camera_info_says_which_is_missing(clip, tmp_path, capsys):
    bag = write_bag(clip, tmp_path / "bag", "sqlite3", info=False)
    assert run(bag, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "no CameraInfo beside /stereo/left/image_raw (expected /stereo/left/camera_info" in err
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_two_pairs_of_topics_need_the_flags_and_the_error_lists_them(clip, tmp_path, capsys):
    bag = write_bag(clip, tmp_path / "bag", "sqlite3", ns=("/stereo/left", "/stereo/right"))
    # cam0/cam1 names pair up too, and image_rect topics are taken as rectified
    other = write_bag(clip, tmp_path / "other", "mcap", ns=("/front/cam0", "/front/cam1"), image="image_rect")
    assert open_bag(other).meta["left_topic"] == "/front/cam0/image_rect"
    both = _two_pair_bag(clip, tmp_path / "both")
    assert run(both, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "2 left/right pairs of image topics found" in err and "/a/left/image_raw (Image)" in err
    assert "/b/right/image_raw (Image)" in err and "--left-topic" in err
    with pytest.raises(InputError, match=r"--left-topic /nope: no such image topic .*image topics: /a/left"):
        open_bag(both, "/nope", "/a/right/image_raw")
    sequence = open_bag(both, "/b/left/image_raw", "/b/right/image_raw")
    assert len(sequence) == FRAMES and sequence.meta["right_topic"] == "/b/right/image_raw"
    assert open_bag(bag).meta["rectification"] == "rectified already"


def _two_pair_bag(clip, path):
    """One bag with the clip on /a/{left,right} and on /b/{left,right}."""
    from rosbags.rosbag2 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    first = write_bag(clip, path.parent / "a", "sqlite3", ns=("/a/left", "/a/right"))
    second = write_bag(clip, path.parent / "b", "sqlite3", ns=("/b/left", "/b/right"))
    store = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=9) as writer:
        for source in (first, second):
            with Reader(source) as reader:
                added = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store) for c in reader.connections}
                for connection, timestamp, data in reader.messages():
                    writer.write(added[connection.id], timestamp, data)
    return path


def test_a_slower_right_camera_is_an_error_with_both_rates(clip, tmp_path, capsys):
    bag = write_bag(clip, tmp_path / "bag", "sqlite3", right_every=2)
    assert run(bag, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert ("/stereo/left/image_raw at 10 Hz (8 frames), /stereo/right/image_raw at 5 Hz (4 frames): "
            "4 frames unpaired") in err
    assert not (tmp_path / "out").exists()


def test_a_few_unpaired_frames_are_left_out_and_reported(sample_root, tmp_path, capsys):
    clip = make_clip(sample_root, tmp_path / "kitti", 24)
    # the right camera misses one frame: 23 pairs, the left frame without a partner is left out, never shifted
    bag = write_bag(clip, tmp_path / "bag", "mcap", right_every=1, skip_right=(11,))
    sequence = open_bag(bag)
    assert len(sequence) == 23 and sequence.meta["unpaired"] == {"left": 1, "right": 0}
    assert [round(t - STAMP0_NS / 1e9, 3) for t in sequence.timestamps[10:12]] == [1.0, 1.2]
    np.testing.assert_array_equal(sequence.frame(11).right, clip.rights[12])  # paired with its own stamp's
    assert run(bag, tmp_path / "out", "--max-frames", "3") == 0
    assert "warning: /stereo/left/image_raw at 10 Hz (24 frames), /stereo/right/image_raw at 10 Hz (23 frames): " \
           "1 frames unpaired" in capsys.readouterr().err


def test_image_encodings_decode_to_what_a_png_reader_gives():
    from rosbags.typesys import Stores, get_typestore

    from egomotion.data.bags import decode_image
    from egomotion.images import ImageError

    types = get_typestore(Stores.ROS2_HUMBLE).types
    Image, Header = types["sensor_msgs/msg/Image"], types["std_msgs/msg/Header"]
    Time = types["builtin_interfaces/msg/Time"]
    header = Header(stamp=Time(sec=1, nanosec=0), frame_id="cam")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)

    def message(encoding, pixels, step_pad=0, bigendian=0):
        rows = pixels.reshape(pixels.shape[0], -1).view(np.uint8)
        rows = np.pad(rows, ((0, 0), (0, step_pad)))
        return Image(header=header, height=pixels.shape[0], width=pixels.shape[1], encoding=encoding,
                     is_bigendian=bigendian, step=rows.shape[1], data=rows.reshape(-1))

    np.testing.assert_array_equal(decode_image(message("rgb8", rgb, step_pad=6), "t"), rgb)
    np.testing.assert_array_equal(decode_image(message("bgr8", rgb[:, :, ::-1].copy()), "t"), rgb)
    grey16 = rng.integers(0, 65536, (20, 30), dtype=np.uint16)
    expected = (grey16 / 257.0).round().astype(np.uint8)
    np.testing.assert_array_equal(decode_image(message("mono16", grey16), "t"), expected)
    np.testing.assert_array_equal(decode_image(message("mono16", grey16.byteswap(), bigendian=1), "t"), expected)
    with pytest.raises(ImageError, match="encoding 'bayer_rggb8' is not supported"):
        decode_image(message("bayer_rggb8", rgb[:, :, 0].copy()), "t")


def test_frames_above_max_pixels_are_refused_from_the_header(clip, tmp_path):
    from egomotion.images import FrameTooLargeError

    for compressed in (False, True):
        bag = write_bag(clip, tmp_path / f"bag{compressed}", "mcap", compressed=compressed)
        sequence = open_bag(bag, max_pixels=448 * 128)
        assert sequence.frame(0).left.shape == (128, 448)
        with pytest.raises(FrameTooLargeError, match="448x128 .* more than the 1000 allowed"):
            open_bag(bag, max_pixels=1000).frame(0)
