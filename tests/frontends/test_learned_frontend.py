"""The learned front end through the public interface: make_frontend, Estimator, ``egomotion run``."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from egomotion.cli import main
from egomotion.data.kitti import open_kitti_sequence
from egomotion.estimator import Estimator, EstimatorConfig
from egomotion.frontends import make_frontend
from egomotion.images import ImageError, resize
from egomotion.models import CheckpointError, NetworkConfig, Networks, save_checkpoint


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _checkpoint(path, size=(448, 128)):
    torch.manual_seed(5)
    nets = Networks.build(NetworkConfig(image_channels=3, input_size=size))
    for net in (nets.flow.net, nets.disparity.net):
        for head in (net.predict2, net.predict3, net.predict4):
            torch.nn.init.normal_(head.weight, std=0.02)
    return path, save_checkpoint(path, nets)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _checkpoint(tmp_path_factory.mktemp("ckpt") / "model.ckpt")


@pytest.fixture(scope="module")
def frames(sample_root):
    seq = open_kitti_sequence(sample_root, "06")
    f0, f1 = seq.frame(0), seq.frame(1)
    cam = seq.camera.scaled(448, 128)
    return [resize(x, 448, 128) for x in (f0.left, f0.right, f1.left)], cam, seq


def test_predict_shapes_ranges_and_identity(checkpoint, frames):
    path, model_id = checkpoint
    frontend = make_frontend("learned", checkpoint=str(path))
    assert frontend.name == "learned" and frontend.model_id == model_id
    images, cam, _ = frames
    out = frontend.predict(*images, cam)
    assert out.flow.shape == (128, 448, 2) and out.flow.dtype == np.float32
    assert out.disparity.shape == (128, 448) and out.disparity.dtype == np.float32
    assert np.isfinite(out.flow).all() and (out.disparity > 0).all()
    assert out.flow_valid.dtype == bool and out.disparity_valid.shape == (128, 448)
    # A pixel whose left-disparity match falls off the image is invalid (the left border).
    assert not out.disparity_valid[:, 0].any()
    assert {"flow", "disparity"} <= set(out.timings_ms)


def test_onnx_and_torch_runtimes_agree(checkpoint, frames):
    images, cam, _ = frames
    onnx_out = make_frontend("learned", checkpoint=str(checkpoint[0])).predict(*images, cam)
    torch_out = make_frontend("learned", checkpoint=str(checkpoint[0]), runtime="torch").predict(*images, cam)
    np.testing.assert_allclose(onnx_out.flow, torch_out.flow, atol=1e-3, rtol=1e-4)
    np.testing.assert_allclose(onnx_out.disparity, torch_out.disparity, atol=1e-3, rtol=1e-4)


def test_other_training_size_is_rescaled(tmp_path, frames):
    """Networks trained at 224x64 run at 448x128: outputs come back in 448x128 pixels (x2)."""
    path, _ = _checkpoint(tmp_path / "small.ckpt", size=(224, 64))
    images, cam, _ = frames
    frontend = make_frontend("learned", checkpoint=str(path), runtime="torch")
    out = frontend.predict(*images, cam)
    assert out.disparity.shape == (128, 448)
    small = frontend._tensor(images[0], "left")
    with torch.no_grad():
        raw = frontend._networks.disparity(torch.from_numpy(small))[0][0, 0].numpy()
    assert out.disparity.mean() == pytest.approx(2.0 * raw.mean(), rel=0.02)


def test_estimator_and_run_command(checkpoint, frames, sample_root, tmp_path):
    images, cam, seq = frames
    frontend = make_frontend("learned", checkpoint=str(checkpoint[0]))
    f0, f1 = seq.frame(0), seq.frame(1)
    motion = Estimator(frontend, EstimatorConfig()).step(f0.left, f0.right, f1.left, seq.camera)
    assert motion.frontend == "learned" and motion.model_id == checkpoint[1]
    assert motion.inlier_mask.shape == (128, 448) and np.isfinite(motion.pose).all()
    out = tmp_path / "run"
    code = main(["run", "--data", str(sample_root), "--sequence", "06",
                 "--max-frames", "3", "--frontend", "learned", "--checkpoint", str(checkpoint[0]),
                 "--out", str(out), "--quiet"])
    assert code == 0
    assert len((out / "poses.txt").read_text().splitlines()) == 3


def test_left_images_only(checkpoint, frames):
    """The learned front end ignores the right image: a sequence run reads only the left ones, the estimator
    takes right_t=None with the same result, and the classical front end refuses None naming right_t."""
    from egomotion.images import ImageError
    from egomotion.odometry import estimate_sequence

    _, _, seq = frames
    estimator = Estimator(make_frontend("learned", checkpoint=str(checkpoint[0])), EstimatorConfig())
    assert not estimator.uses_right_image
    f0, f1 = seq.frame(0), seq.frame(1, right=False)
    assert f1.right is None
    with_right = estimator.step(f0.left, f0.right, f1.left, seq.camera)
    without = estimator.step(f0.left, None, f1.left, seq.camera)
    np.testing.assert_array_equal(with_right.pose, without.pose)
    read = []
    original = type(seq).frame
    try:
        type(seq).frame = lambda self, i, right=True: read.append(right) or original(self, i, right)
        motions = estimate_sequence(seq.truncated(3), estimator)
    finally:
        type(seq).frame = original
    assert len(motions) == 2 and read == [False, False, False]
    classical = Estimator(make_frontend("classical"), EstimatorConfig())
    with pytest.raises(ImageError, match="right_t"):
        classical.step(f0.left, None, f1.left, seq.camera)


def test_a_frame_prepared_ahead_skips_the_disparity_network(checkpoint, frames):
    """Estimator.prepare runs the disparity network on a frame before the next one exists (the worker does it
    between frames); the step then runs only the flow network and gives the identical motion."""
    _, _, seq = frames
    estimator = Estimator(make_frontend("learned", checkpoint=str(checkpoint[0])), EstimatorConfig())
    f0, f1 = seq.frame(0), seq.frame(1)
    prepared = estimator.prepare(f0.left, f0.right, seq.camera)
    ahead = estimator.step(f0.left, f0.right, f1.left, seq.camera, prepared=prepared)
    plain = estimator.step(f0.left, f0.right, f1.left, seq.camera)
    np.testing.assert_array_equal(ahead.pose, plain.pose)
    np.testing.assert_array_equal(ahead.depth, plain.depth)
    assert "disparity" not in ahead.timings_ms and "flow" in ahead.timings_ms and ahead.timings_ms["prepared_ahead"] > 0
    assert "disparity" in plain.timings_ms


def test_prepare_and_predict_refuse_a_camera_of_another_size(checkpoint, frames):
    _, _, seq = frames
    frontend = make_frontend("learned", checkpoint=str(checkpoint[0]))
    image = resize(seq.frame(0).left, 448, 128)
    other = seq.camera.scaled(224, 64)
    with pytest.raises(ImageError, match="camera is 224x64 but the images are 448x128"):
        frontend.prepare(image, None, other)
    with pytest.raises(ImageError, match="camera is 224x64 but the images are 448x128"):
        frontend.predict(image, None, image, other)


def test_errors_are_clear(checkpoint, frames, tmp_path):
    images, cam, _ = frames
    with pytest.raises(ValueError, match="runtime"):
        make_frontend("learned", checkpoint=str(checkpoint[0]), runtime="tensorrt")
    with pytest.raises(CheckpointError, match="not found"):
        make_frontend("learned", checkpoint=str(tmp_path / "nope.ckpt"))
    frontend = make_frontend("learned", checkpoint=str(checkpoint[0]), runtime="torch")
    with pytest.raises(ImageError, match="left_t1"):
        frontend.predict(images[0], images[1], images[2][:64], cam)
    with pytest.raises(ImageError, match="camera"):
        frontend.predict(*images, cam.scaled(224, 64))
