"""The CPU training recipe: pseudo-labels from the classical front end, stereo disparity networks, the staged
recipe and its resume, the trainer's seeding and resume defects, adaptation, shipping weights as float16."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from egomotion.cli import main
from egomotion.data.kitti import DatasetError
from egomotion.geometry import RansacConfig
from egomotion.losses.refinement import ransac_inliers, sample_seed
from egomotion.models import load_checkpoint, read_header, save_checkpoint
from egomotion.models.networks import NetworkConfig, Networks
from egomotion.train.recipe import Stage, run_recipe
from egomotion.train.adapt import adapt
from egomotion.train.teacher import LabellingCancelled, compute_teacher_labels, teacher_loss
from egomotion.train.trainer import ResumeError, Trainer
from test_train import TINY, few_frames_root, tiny_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_teacher_labels_are_the_classical_front_ends_and_need_no_ground_truth(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 13))
    assert not (root / "poses").exists()  # nothing to read: the labels come from the images alone
    trainer = Trainer(tiny_config(root, tmp_path / "out", size=(224, 64), teacher=True, photometric_from_step=4))
    labels = trainer.dataset.teacher
    assert labels is not None and len(labels.flow) == len(trainer.pairs) == 4
    coverage = labels.coverage()
    # most of a KITTI street is matched (the flow inside the border the classical front end keeps)
    assert coverage["flow"] > 0.3 and coverage["disparity"] > 0.5
    item = trainer.dataset[0]
    assert item["teacher_flow"].shape == (2, 64, 224) and item["teacher_disparity"].shape == (1, 64, 224)
    # forward driving: the flow points away from the focus of expansion, so left of it mostly leftwards
    flow, valid = labels.flow[0].astype(np.float32), labels.flow_valid[0]
    pair = trainer.pairs[0]
    forward = pair.i1 > pair.i0
    left_half = valid[:, :80]
    mean_u = float(flow[:, :80, 0][left_half].mean())
    assert (mean_u < 0) == forward
    disparity = labels.disparity[0].astype(np.float32)[labels.disparity_valid[0]]
    assert 0.5 < float(np.median(disparity)) < 20  # px at 224 wide: KITTI's street depths


def test_a_cancel_stops_the_labelling_at_the_next_pair(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 14))
    trainer = Trainer(tiny_config(root, tmp_path / "out", size=(224, 64)))  # no teacher: its pairs, unlabelled
    assert len(trainer.pairs) == 6
    asked = []

    def cancelled() -> bool:  # a cancel that arrives while the third pair is labelled
        asked.append(len(asked))
        return len(asked) > 3

    with pytest.raises(LabellingCancelled, match="after 3 of 6 pairs"):
        compute_teacher_labels(trainer.sources, trainer.pairs, (224, 64), cancelled)
    assert len(asked) == 4  # asked once a pair, and not again after it answered True
    labels = compute_teacher_labels(trainer.sources, trainer.pairs, (224, 64), lambda: False)
    assert len(labels.flow) == 6


def test_an_adaptation_cancelled_while_labelling_trains_nothing_and_writes_no_model(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 14))
    asked = []

    def should_stop(seconds: float) -> bool:
        asked.append(seconds)
        return True

    with pytest.raises(LabellingCancelled):
        adapt(root, "06", tmp_path / "adapt", minutes=1, threads=1, should_stop=should_stop)
    assert asked == [0.0]  # before the first pair's label: the training never began
    assert not (tmp_path / "adapt" / "model.ckpt").exists()


def test_teacher_loss_is_zero_at_the_labels_and_masked():
    flow = torch.randn(2, 2, 16, 32)
    disp = torch.rand(2, 2, 16, 32) * 5
    batch = {"teacher_flow": flow.clone(), "teacher_flow_valid": torch.ones(2, 1, 16, 32),
             "teacher_disparity": disp[:, :1].clone(), "teacher_disparity_valid": torch.ones(2, 1, 16, 32)}
    exact, scalars = teacher_loss([flow], [disp], batch, (1.0,))
    assert float(exact) < 1e-2 and float(scalars["teacher_flow_epe"]) < 1e-2
    shifted, _ = teacher_loss([flow + 1.0], [disp], batch, (1.0,))
    assert float(shifted) == pytest.approx(np.sqrt(2.0), abs=0.01)  # a 1 px shift in u and v
    batch["teacher_flow_valid"] = torch.zeros(2, 1, 16, 32)  # nothing labelled: nothing to pull towards
    masked, _ = teacher_loss([flow + 1.0], [disp], batch, (1.0,))
    assert float(masked) < 1e-2


def test_teacher_phase_trains_only_on_labels_then_the_paper_losses_join(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 13))
    trainer = Trainer(tiny_config(root, tmp_path / "out", teacher=True, photometric_from_step=2, refine_from_step=3,
                                  steps=4, lr=1e-3))
    assert [trainer.phase(s) for s in range(4)] == ["teacher", "teacher", "base", "refinement"]
    assert trainer.describe()["refine_from_step"] == 3
    teacher_only = Trainer(tiny_config(root, tmp_path / "only", teacher=True, photometric_from_step=4, steps=4))
    assert teacher_only.describe()["refine_from_step"] is None  # the paper's losses never start: no refinement
    summary = trainer.run()
    log = [json.loads(line) for line in (tmp_path / "out" / "train_log.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in log] == ["teacher", "teacher", "base", "refinement"]
    assert "photometric" not in log[0] and "teacher_flow_epe" in log[0]
    assert "photometric" in log[2] and "teacher_flow_epe" in log[2] and "inlier_fraction" in log[3]
    assert summary["steps"] == 4


def test_guided_inputs_change_the_teacher_phase_and_bad_values_are_named(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(10, 13))
    with pytest.raises(ValueError, match="guided_inputs is a fraction"):
        Trainer(tiny_config(root, tmp_path / "a", teacher=True, guided_inputs=1.5))
    with pytest.raises(ValueError, match="guided_inputs need the teacher"):
        Trainer(tiny_config(root, tmp_path / "b", guided_inputs=0.5))
    first_epe = {}
    for fraction in (0.0, 1.0):  # the same seed, data and weights: only the guided inputs differ
        out = tmp_path / f"guided-{fraction}"
        Trainer(tiny_config(root, out, teacher=True, photometric_from_step=2, steps=2, guided_inputs=fraction)).run()
        log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
        assert [r["phase"] for r in log] == ["teacher", "teacher"]
        first_epe[fraction] = log[0]["teacher_flow_epe"]
    assert first_epe[0.0] != pytest.approx(first_epe[1.0], rel=1e-3)


def test_stereo_disparity_network_sees_both_images(tmp_path):
    config = NetworkConfig(image_channels=1, input_size=TINY, disparity_input="stereo")
    nets = Networks.build(config)
    assert nets.disparity.net.conv1[0].in_channels == 2
    left = torch.rand(1, 1, 32, 112)
    a = nets.disparity(torch.cat((left, left), dim=1))[0]
    b = nets.disparity(torch.cat((left, torch.roll(left, 5, dims=-1)), dim=1))[0]
    assert not torch.allclose(a, b)  # the right image changes the answer
    with pytest.raises(ValueError, match="disparity_input"):
        NetworkConfig(disparity_input="mono")
    # old checkpoints (no such key) stay the paper's monocular network
    assert NetworkConfig.from_dict({"image_channels": 1}).disparity_input == "left"

    from egomotion.camera import Camera
    from egomotion.frontends.learned import LearnedFrontend
    from egomotion.images import ImageError

    path = tmp_path / "stereo.ckpt"
    save_checkpoint(path, nets)
    images = [np.random.default_rng(i).integers(0, 255, (32, 112), dtype=np.uint8) for i in range(3)]
    camera = Camera(100.0, 100.0, 56.0, 16.0, 0.5, 112, 32)
    for runtime in ("torch", "onnx"):
        frontend = LearnedFrontend(path, runtime=runtime)
        assert frontend.uses_right_image
        out = frontend.predict(images[0], images[1], images[2], camera)
        assert out.disparity.shape == (32, 112)
        with pytest.raises(ImageError, match="right image"):
            frontend.predict(images[0], None, images[2], camera)
    onnx, eager = (LearnedFrontend(path, runtime=r).predict(images[0], images[1], images[2], camera) for r in ("onnx", "torch"))
    np.testing.assert_allclose(onnx.disparity, eager.disparity, atol=1e-3)


def test_training_ransac_draws_new_samples_each_step_and_sample():
    """The defect: one seed for every step and sample drew the same subsample and triples every time."""
    keys = {sample_seed((0, step, 0), sample) for step in range(5) for sample in range(4)}
    assert len(keys) == 20 and sample_seed((0, 3, 0), 1) == sample_seed((0, 3, 0), 1)
    assert sample_seed(None, 0) is None
    rng = np.random.default_rng(0)
    # two identical samples of noise (the draw decides the answer)
    flow = torch.from_numpy(rng.normal(0, 3, (1, 2, 24, 40)).astype(np.float32)).repeat(2, 1, 1, 1)
    disp = torch.from_numpy(rng.uniform(1, 10, (1, 1, 24, 40)).astype(np.float32)).repeat(2, 1, 1, 1)
    k = torch.tensor([[40.0, 40.0, 20.0, 12.0, 0.5]] * 2)
    config = RansacConfig(hypotheses=10, threshold_px=1.0, max_points=200, seed=0, min_inliers=3)
    fixed = ransac_inliers(flow, disp, k, config, min_inliers=1)[0]
    assert torch.equal(fixed[0], fixed[1])  # the defect's behaviour: every sample (and step) draws the same ...
    keyed = ransac_inliers(flow, disp, k, config, min_inliers=1, seed_key=(0, 1, 0))[0]
    assert not torch.equal(keyed[0], keyed[1])  # ... now each sample its own draw
    steps = [ransac_inliers(flow, disp, k, config, min_inliers=1, seed_key=(0, s, 0))[0] for s in (1, 2)]
    assert torch.equal(steps[0], ransac_inliers(flow, disp, k, config, min_inliers=1, seed_key=(0, 1, 0))[0])
    assert not torch.equal(steps[0], steps[1])  # ... and now a new draw each step (reproducibly)


def test_resume_without_a_checkpoint_is_refused_and_keeps_the_log(tmp_path, sample_root, capsys):
    root = few_frames_root(tmp_path, sample_root, range(0, 3))
    out = tmp_path / "run"
    out.mkdir()
    (out / "train_log.jsonl").write_text('{"step": 1}\n')
    with pytest.raises(ResumeError, match="last.ckpt not found"):
        Trainer(tiny_config(root, out, resume=True))
    assert main(["train", "--data", str(root), "--size", "112x32", "--steps", "1", "--resume", "--out", str(out)]) == 2
    assert "nothing to continue" in capsys.readouterr().err
    assert (out / "train_log.jsonl").read_text() == '{"step": 1}\n'


def test_recipe_runs_its_stages_in_order_and_resumes(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(0, 3))
    stages = (Stage("a", (112, 32), steps=2, batch_size=2, lr=1e-3, teacher_only=True),
              Stage("b", (224, 64), steps=2, batch_size=2, lr=1e-4, teacher_only=False, teacher_weight=0.1))
    base = tiny_config(root, tmp_path / "recipe", channels=1, disparity_input="stereo")
    result = run_recipe(base, stages)
    assert result["finished"] and result["checkpoint"].endswith("b/last.ckpt")
    first, second = (load_checkpoint(tmp_path / "recipe" / s / "last.ckpt") for s in ("a", "b"))
    assert first.networks.config.input_size == (112, 32) and second.networks.config.input_size == (224, 64)
    assert second.networks.config.disparity_input == "stereo"
    assert second.train["config"]["init"].endswith("a/last.ckpt")
    log = [json.loads(line) for line in (tmp_path / "recipe" / "b" / "train_log.jsonl").read_text().splitlines()]
    assert [r["phase"] for r in log] == ["refinement", "refinement"]
    again = run_recipe(base, stages)  # everything done: skipped, same model
    assert all(s.get("skipped") for s in again["stages"])
    assert load_checkpoint(again["checkpoint"]).model_id == second.model_id


def test_ship_model_writes_float16_weights_that_load_as_float32(tmp_path):
    nets = Networks.build(NetworkConfig(image_channels=1, input_size=TINY, disparity_input="stereo"))
    source = tmp_path / "trained.ckpt"
    trainer_like = torch.optim.Adam(list(nets.flow.parameters()) + list(nets.disparity.parameters()))
    save_checkpoint(source, nets, step=7, optimizer=trainer_like)
    shipped = tmp_path / "shipped.safetensors"
    assert main(["ship-model", "--checkpoint", str(source), "--out", str(shipped)]) == 0
    assert shipped.stat().st_size < 0.6 * source.stat().st_size  # half the weights' bytes, no optimizer state
    from safetensors import safe_open

    with safe_open(str(shipped), framework="pt") as handle:
        assert {handle.get_tensor(k).dtype for k in handle.keys()} == {torch.float16}
        assert not any(k.startswith("optimizer.") for k in handle.keys())
    loaded = load_checkpoint(shipped)
    assert loaded.model_id == read_header(shipped)["model_id"]  # the id is that of the stored weights
    assert all(p.dtype == torch.float32 for p in loaded.networks.flow.parameters())
    for a, b in zip(loaded.networks.flow.parameters(), nets.flow.parameters()):
        torch.testing.assert_close(a, b, atol=2e-3, rtol=2e-3)


def test_zoom_augment_moves_the_labels_with_the_images():
    """A horizontal ramp image shifted by a constant flow: after the zoom the label is the zoomed shift, and it
    still maps the zoomed first image onto the zoomed second one; a mirrored pair's label is mirrored and negated."""
    from egomotion.train.augment import ZoomConfig, zoom_augment

    height, width, shift = 32, 64, 2.0
    xs = torch.linspace(0, 1, width).view(1, 1, 1, width).expand(1, 1, height, width)
    image0 = torch.sin(xs * 12.0)
    image1 = torch.sin((xs - shift / (width - 1)) * 12.0)  # image0 moved right by `shift` px
    flow_inputs = torch.cat((image0, image1), dim=1).repeat(2, 1, 1, 1)
    labels = {"teacher_flow": torch.tensor([shift, 0.0]).view(1, 2, 1, 1).expand(2, 2, height, width).clone(),
              "teacher_flow_valid": torch.ones(2, 1, height, width),
              "teacher_disparity": torch.full((2, 1, height, width), 4.0),
              "teacher_disparity_valid": torch.ones(2, 1, height, width)}
    generator = torch.Generator().manual_seed(0)
    flows, disps, out = zoom_augment(flow_inputs, flow_inputs[:, :1], labels, generator,
                                     ZoomConfig(zoom=(1.5, 1.5), flip=0.0))
    assert disps.shape == (2, 1, height, width)
    torch.testing.assert_close(out["teacher_flow"][:, 0], torch.full((2, height, width), 1.5 * shift))
    torch.testing.assert_close(out["teacher_disparity"], torch.full((2, 1, height, width), 6.0))
    # the zoomed label maps the zoomed images: x in image 0 is x + 1.5 * shift in image 1 (inside the image)
    a, b = flows[0, 0, 5], flows[0, 1, 5]
    k = int(round(1.5 * shift))
    torch.testing.assert_close(a[: width - k], b[k:], atol=0.05, rtol=0)
    flows, _, out = zoom_augment(flow_inputs, flow_inputs[:, :1], labels, torch.Generator().manual_seed(0),
                                 ZoomConfig(zoom=(1.0, 1.0), flip=1.0))
    torch.testing.assert_close(flows, flow_inputs.flip(-1))
    torch.testing.assert_close(out["teacher_flow"][:, 0], torch.full((2, height, width), -shift))


def test_guess_augment_labels_the_residual_that_maps_the_warped_image():
    """A smooth image moved by a known, non-uniform flow: a guided sample's label is the residual that maps image 0
    onto the guess-warped image 1 (and composed with the guess gives the flow); an unguided sample is untouched."""
    from egomotion.train.augment import GuessConfig, guess_augment

    height, width = 32, 64
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                            indexing="ij")

    def pattern(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return 0.5 + 0.25 * torch.sin(x * 0.3) + 0.2 * torch.cos(y * 0.25 + x * 0.05)

    flow = torch.stack((2.0 + 0.02 * xs, torch.full_like(xs, 0.5)))  # x moves to x + flow(x)
    image0 = pattern(xs, ys)
    image1 = pattern((xs - 2.0) / 1.02, ys - 0.5)  # image1(x + flow(x)) = image0(x)
    flow_inputs = torch.stack((image0, image1))[None].repeat(2, 1, 1, 1)
    valid = torch.ones(2, 1, height, width)
    valid[:, :, 10:14, 20:30] = 0  # a hole the guess fills
    labels = {"teacher_flow": flow[None].repeat(2, 1, 1, 1), "teacher_flow_valid": valid}
    config = GuessConfig(fraction=1.0, scale=(1.3, 1.3), shift_px=0.0)
    inputs, out = guess_augment(flow_inputs, labels, torch.Generator().manual_seed(0), config)
    torch.testing.assert_close(inputs[:, 0], flow_inputs[:, 0])  # image 0 as it was
    residual, kept = out["teacher_flow"][0], out["teacher_flow_valid"][0, 0] > 0
    assert not kept[10:14, 20:30].any() and kept.float().mean() > 0.8
    # the guess G was 1.3 x the flow L = a + b x: r + G(x + r) = L(x) gives r = -0.3 L(x) / (1 + 1.3 b)
    torch.testing.assert_close(residual[0][kept], -0.3 * flow[0][kept] / (1 + 1.3 * 0.02), atol=0.03, rtol=0)
    import torch.nn.functional as F

    grid = torch.stack((2 * (xs + residual[0]) / (width - 1) - 1, 2 * (ys + residual[1]) / (height - 1) - 1), dim=-1)
    landed = F.grid_sample(inputs[:1, 1:], grid[None], align_corners=True, padding_mode="border")[0, 0]
    inner = kept.clone()
    inner[:, :4] = inner[:, -8:] = inner[:2] = inner[-2:] = False
    assert float((landed - image0).abs()[inner].max()) < 0.02
    untouched, same = guess_augment(flow_inputs, labels, torch.Generator().manual_seed(0), GuessConfig(fraction=0.0))
    assert untouched is flow_inputs and same is labels


def test_left_only_sequences_train_the_flow_network_only(tmp_path, sample_root, shared_data):
    root = few_frames_root(tmp_path, sample_root, range(10, 13))
    mono = tmp_path / "mono"
    src = shared_data / "kitti_odom_07_mono_f000-159" / "sequences" / "07"
    (mono / "sequences" / "07" / "image_0").mkdir(parents=True)
    for i in range(3):
        (mono / "sequences" / "07" / "image_0" / f"{i:06d}.png").symlink_to(src / "image_0" / f"{i:06d}.png")
    (mono / "sequences" / "07" / "calib.txt").symlink_to(src / "calib.txt")
    both = [str(root), str(mono)]
    trainer = Trainer(replace(tiny_config(root, tmp_path / "out", teacher=True, flow_sequences=["07"],
                                          photometric_from_step=4, geometric_augment=True), data=both))
    assert [(s.name, s.stereo) for s in trainer.sources] == [("06", True), ("07", False)]
    labels = trainer.dataset.teacher
    mono_pairs = [k for k, p in enumerate(trainer.pairs) if not trainer.sources[p.source].stereo]
    assert len(mono_pairs) == 4
    assert all(labels.flow_valid[k].mean() > 0.3 and not labels.disparity_valid[k].any() for k in mono_pairs)
    assert trainer.run()["steps"] == 4
    with pytest.raises(ValueError, match="teacher-only"):
        Trainer(replace(tiny_config(root, tmp_path / "bad", teacher=True, flow_sequences=["07"]), data=both))
    with pytest.raises(DatasetError, match="flow sequence 99"):
        Trainer(tiny_config(root, tmp_path / "bad2", teacher=True, flow_sequences=["99"], photometric_from_step=4))


def test_max_pairs_keeps_an_even_spread(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(0, 6))  # 10 pairs (5 steps, both time orders)
    trainer = Trainer(tiny_config(root, tmp_path / "out", max_pairs=3))
    everything = Trainer(tiny_config(root, tmp_path / "all"))
    assert len(everything.pairs) == 10 and len(trainer.pairs) == 3
    assert trainer.pairs == [everything.pairs[0], everything.pairs[4], everything.pairs[9]]
