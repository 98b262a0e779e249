"""The trainer: data sources and lists, sampling, overfitting real frames, resume, the CLI, the GPU script on CPU."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
import torch

from egomotion.cli import main
from egomotion.data.kitti import DatasetError
from egomotion.models import load_checkpoint
from egomotion.train.config import TrainConfig
from egomotion.train.dataset import EpochBatchSampler, StereoPairDataset, build_pairs
from egomotion.train.sources import find_sources
from egomotion.train.splits import PAPER_EXCLUSION_FILES, parse_exclusion_line, parse_sequences, read_exclusions
from egomotion.train.trainer import Trainer

TINY = (112, 32)  # the smallest sensible size (7 x 2 at the bottleneck): keeps these runs to seconds


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def few_frames_root(tmp_path: Path, sample_root: Path, frames: range, name: str = "06") -> Path:
    """A KITTI odometry root with links to a few real frames of the bundled 06 sample."""
    src = sample_root / "sequences" / "06"
    root = tmp_path / "kitti"
    seq = root / "sequences" / name
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for i in frames:
            (seq / cam / f"{i:06d}.png").symlink_to(src / cam / f"{i:06d}.png")
    shutil.copy(src / "calib.txt", seq / "calib.txt")
    return root


def raw_root(tmp_path: Path, sample_root: Path, frames: range) -> Path:
    """A KITTI raw layout (date/drive/image_02/data) over the bundled 06 frames, with a calib_cam_to_cam.txt."""
    src = sample_root / "sequences" / "06"
    rows = {line.split(":")[0]: line.split(":")[1] for line in (src / "calib.txt").read_text().splitlines() if ":" in line}
    date = tmp_path / "raw" / "2011_09_30"
    drive = date / "2011_09_30_drive_0020_sync"
    for cam, odo in (("image_02", "image_0"), ("image_03", "image_1")):
        (drive / cam / "data").mkdir(parents=True)
        for i in frames:
            (drive / cam / "data" / f"{i:010d}.png").symlink_to(src / odo / f"{i:06d}.png")
    (date / "calib_cam_to_cam.txt").write_text(f"P_rect_02:{rows['P0']}\nP_rect_03:{rows['P1']}\n")
    return tmp_path / "raw"


def tiny_config(data: Path, out: Path, **overrides) -> TrainConfig:
    settings = dict(data=[str(data)], out=str(out), size=TINY, batch_size=2, steps=4, tensorboard=False,
                    progress=False, log_every=1, checkpoint_every=1000, threads=1)
    settings.update(overrides)
    return TrainConfig(**settings)


# ---------------------------------------------------------------- data


def test_lists_and_exclusion_formats(tmp_path):
    assert parse_sequences(None) is None and parse_sequences("all") is None
    assert parse_sequences("00, 06") == ["00", "06"]
    listing = tmp_path / "seqs.txt"
    listing.write_text("# pose training\n00\n01 02\n")
    assert parse_sequences(str(listing)) == ["00", "01", "02"]
    assert parse_exclusion_line("2011_09_26/2011_09_26_drive_0002_sync 0000000069 l") == ("2011_09_26_drive_0002_sync", 69)
    assert parse_exclusion_line("000002_10 2011_09_26/2011_09_26_drive_0005_sync 0000000010") == \
        ("2011_09_26_drive_0005_sync", 10)
    assert parse_exclusion_line("06 000012") == ("06", 12)
    assert parse_exclusion_line("just words") is None
    bad = tmp_path / "bad.txt"
    bad.write_text("06 000001\nnot a frame line\n")
    with pytest.raises(DatasetError, match="bad.txt:2"):
        read_exclusions([bad])
    # The paper's exclusion lists shipped with the package parse completely.
    assert len(read_exclusions([p for p in PAPER_EXCLUSION_FILES if p.is_file()])) > 600


def test_pairs_respect_exclusions_radius_and_holes(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(0, 6))
    (root / "sequences" / "06" / "image_0" / "000003.png").unlink()
    (root / "sequences" / "06" / "image_1" / "000003.png").unlink()  # a hole: frames 0,1,2,4,5
    sources = find_sources([root])
    pairs = build_pairs(sources, max_gap=1, both_directions=False)
    frames = [(sources[0].frames[p.i0], sources[0].frames[p.i1]) for p in pairs]
    assert frames == [(0, 1), (1, 2), (4, 5)]  # no (2, 4): that is not a one-frame step
    assert len(build_pairs(sources, 1)) == 6  # both time orders
    kept = build_pairs(sources, 1, exclusions={("06", 1)}, both_directions=False)
    assert [(sources[0].frames[p.i0], sources[0].frames[p.i1]) for p in kept] == [(4, 5)]
    assert build_pairs(sources, 1, exclusions={("06", 4)}, exclude_radius=1, both_directions=False) == pairs[:2]


def test_dataset_items_and_raw_layout(tmp_path, sample_root):
    root = raw_root(tmp_path, sample_root, range(0, 4))
    sources = find_sources([root])
    assert [(s.name, s.layout, len(s)) for s in sources] == [("2011_09_30_drive_0020_sync", "raw", 4)]
    assert sources[0].camera.baseline == pytest.approx(0.537, abs=1e-3)
    eigen = tmp_path / "eigen.txt"
    eigen.write_text("2011_09_30/2011_09_30_drive_0020_sync 0000000003 l\n")
    pairs = build_pairs(sources, 1, read_exclusions([eigen]))
    assert len(pairs) == 4  # (0,1), (1,2) both ways; everything touching frame 3 dropped
    item = StereoPairDataset(sources, pairs, TINY, channels=3)[0]
    assert item["left0"].shape == (3, 32, 112) and item["left0"].dtype == torch.float32
    assert 0.0 <= float(item["left0"].min()) and float(item["left0"].max()) <= 1.0
    assert torch.equal(item["left0"][0], item["left0"][2])  # grey replicated to 3 channels
    cam = sources[0].camera.scaled(*TINY)
    assert item["intrinsics"].tolist() == pytest.approx([cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline])
    with pytest.raises(DatasetError, match="not found"):
        find_sources([root], sequences=["2011_09_30_drive_9999_sync"])


def test_sampler_is_reproducible_and_splits_ranks():
    full = list(EpochBatchSampler(10, 2, total_steps=7, seed=3))
    assert full == list(EpochBatchSampler(10, 2, total_steps=7, seed=3))
    assert list(EpochBatchSampler(10, 2, total_steps=7, start_step=4, seed=3)) == full[4:]  # resume
    epoch0 = [i for b in full[:5] for i in b]
    assert sorted(epoch0) == list(range(10))  # one epoch is a permutation
    r0 = list(EpochBatchSampler(10, 2, total_steps=2, seed=3, rank=0, world_size=2))
    r1 = list(EpochBatchSampler(10, 2, total_steps=2, seed=3, rank=1, world_size=2))
    assert not {i for b in r0 for i in b} & {i for b in r1 for i in b}


# ---------------------------------------------------------------- training


@pytest.mark.slow
def test_overfitting_real_frames_lowers_photometric_loss(tmp_path, sample_root):
    """Three real KITTI 06 frames (four stereo-pair samples): >= 30 % lower photometric loss within 600 steps
    (a step budget, not a time one: a loaded machine takes longer for the same steps), measured on all four samples
    without augmentation."""
    root = few_frames_root(tmp_path, sample_root, range(20, 23))
    trainer = Trainer(tiny_config(root, tmp_path / "out", size=(224, 64), steps=100_000, lr=1e-3, augment=False,
                                  refinement=False))
    assert len(trainer.dataset) == 4
    items = [trainer.dataset[i] for i in range(4)]
    everything = {k: torch.stack([it[k] for it in items]) for k in items[0]}

    def photometric() -> float:
        trainer.flow_model.eval(), trainer.disparity_model.eval()
        with torch.no_grad():
            return float(trainer.compute_loss(everything, refine=False)[1]["photometric"])

    before = photometric()
    started, after, steps = time.perf_counter(), before, 0
    loader = iter(trainer.loader())
    while steps < 600:
        scalars, _ = trainer.train_step(next(loader))
        assert scalars["skipped"] == 0.0
        steps += 1
        if steps % 20 == 0:
            after = photometric()
            if after <= 0.65 * before:
                break
    elapsed = time.perf_counter() - started
    print(f"photometric {before:.4f} -> {after:.4f} ({1 - after / before:.0%}) in {steps} steps, {elapsed:.0f} s")
    assert after <= 0.7 * before


def test_resume_continues_step_count_and_optimizer(tmp_path, sample_root):
    """3 steps, then a resumed run to 5, equals an uninterrupted 5-step run (refinement on from step 2).

    A constant learning rate: the schedule's milestones are fractions of --steps, so a run that was
    really interrupted (same --steps) keeps them; a 3-step run standing in for it would not.
    """
    root = few_frames_root(tmp_path, sample_root, range(0, 4))
    common = dict(steps=5, refine_from_step=2, seed=1, lr_decay_at=())
    straight = Trainer(tiny_config(root, tmp_path / "straight", **common))
    straight.run()

    first = Trainer(tiny_config(root, tmp_path / "resumed", **{**common, "steps": 3}))
    first.run()
    saved = load_checkpoint(tmp_path / "resumed" / "last.ckpt")
    assert saved.step == 3
    second = Trainer(tiny_config(root, tmp_path / "resumed", resume=True, **common))
    assert second.step == 3
    state, expected = second.optimizer.state_dict()["state"], first.optimizer.state_dict()["state"]
    assert set(state) == set(expected)
    for index in expected:
        assert float(state[index]["step"]) == 3.0
        assert torch.equal(state[index]["exp_avg_sq"], expected[index]["exp_avg_sq"])
    summary = second.run()
    assert summary["steps"] == 5 and summary["steps_this_run"] == 2
    log = [json.loads(line) for line in (tmp_path / "resumed" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5]
    assert [r["phase"] for r in log] == ["base", "base", "refinement", "refinement", "refinement"]
    final, reference = load_checkpoint(tmp_path / "resumed" / "last.ckpt"), load_checkpoint(tmp_path / "straight" / "last.ckpt")
    assert final.step == 5
    for a, b in zip(final.networks.flow.parameters(), reference.networks.flow.parameters()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
    for a, b in zip(final.networks.disparity.parameters(), reference.networks.disparity.parameters()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_train_command_writes_log_checkpoint_and_tensorboard(tmp_path, sample_root, capsys):
    root = few_frames_root(tmp_path, sample_root, range(0, 3))
    out = tmp_path / "run"
    code = main(["train", "--data", str(root), "--sequences", "06", "--size", "112x32", "--steps", "2",
                 "--batch-size", "2", "--refine-from-step", "1", "--image-every", "1", "--threads", "1",
                 "--quiet", "--out", str(out)])
    assert code == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2]
    assert all({"step", "loss", "photometric"} <= set(r) for r in log) and "inlier_fraction" in log[1]
    ckpt = load_checkpoint(out / "last.ckpt")
    assert ckpt.model_id == printed["model_id"] and ckpt.step == 2
    assert ckpt.networks.config.image_channels == 1  # grey KITTI data: the grey path
    assert ckpt.train["config"]["sequences"] == ["06"]
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    # Bad input: one-line errors, exit code 2.
    assert main(["train", "--data", str(root), "--size", "100x32", "--steps", "1", "--out", str(out)]) == 2
    assert "multiples of 16" in capsys.readouterr().err
    assert main(["train", "--data", str(root), "--sequences", "99", "--steps", "1", "--out", str(out)]) == 2
    assert "99" in capsys.readouterr().err


def test_gpu_script_runs_on_cpu(tmp_path, shared_data, capsys):
    from benchmarks.train_gpu import beats_classical
    from benchmarks.train_gpu import main as train_gpu

    result = train_gpu(["--steps", "2", "--size", "112x32", "--eval-frames", "3", "--threads", "1",
                        "--data-root", str(shared_data), "--out", str(tmp_path / "gpu")])
    text = capsys.readouterr().out
    # the verdict it prints is the one its own rows give (the clips where learned has the lower ATE)
    verdict = next(line for line in text.splitlines() if line.startswith("learned beats classical on: "))
    wins = beats_classical(result["evaluation"])
    assert verdict.split(": ", 1)[1] == (", ".join(wins) if wins else "no extract")
    assert result["beats_classical_on"] == wins
    assert {r["model_id"] for r in result["evaluation"] if r["frontend"] == "learned"} == {result["model_id"]}
    trained = [json.loads(line) for line in (tmp_path / "gpu" / "train_log.jsonl").read_text().splitlines()]
    assert trained[-1]["step"] == 2 and all(r["loss"] > 0 for r in trained)
    assert result["steps"] == 2 and Path(result["checkpoint"]).is_file()
    clips = {r["clip"] for r in result["evaluation"]}
    assert {"kitti_odom_00_stereo_f000-099", "kitti_odom_06_stereo_f000-050"} <= clips
    assert {r["frontend"] for r in result["evaluation"]} == {"learned", "classical"}
    assert all(r["ate_rmse_m"] is not None for r in result["evaluation"])
    assert json.loads((tmp_path / "gpu" / "summary.json").read_text())["model_id"] == result["model_id"]


def test_phases_and_schedule_follow_the_paper(tmp_path, sample_root):
    root = few_frames_root(tmp_path, sample_root, range(0, 5))  # 8 pairs: 4 steps an epoch at batch 2
    by_steps = Trainer(tiny_config(root, tmp_path / "a", steps=50, lr=1e-4))
    assert by_steps.refine_start == 8  # the paper's 8 of 50 epochs, as a fraction of --steps
    assert [by_steps.lr_at(s) for s in (0, 29, 30, 39, 40)] == pytest.approx([1e-4, 1e-4, 5e-5, 5e-5, 2.5e-5])
    by_epochs = Trainer(tiny_config(root, tmp_path / "b", steps=None, epochs=10))
    assert by_epochs.steps_per_epoch == 4 and by_epochs.total_steps == 40 and by_epochs.refine_start == 32
    ablation = Trainer(tiny_config(root, tmp_path / "c", refinement=False))
    assert not ablation.refining(10 ** 9)


def test_bf16_autocast_where_the_cpu_computes_it(tmp_path, sample_root):
    """--amp auto: bf16 for the networks on a CPU with bf16 hardware (this machine's AMX), float32 elsewhere;
    the networks then really run in bf16 and the weights stay float32."""
    from egomotion.train.trainer import cpu_computes_bf16

    root = few_frames_root(tmp_path, sample_root, range(0, 3))
    auto = Trainer(tiny_config(root, tmp_path / "auto", device="cpu"))
    assert auto.amp == cpu_computes_bf16()
    assert not Trainer(tiny_config(root, tmp_path / "off", device="cpu", amp="off")).amp
    forced = Trainer(tiny_config(root, tmp_path / "on", device="cpu", amp="on"))
    batch = next(iter(forced.loader()))
    seen = []
    hook = forced.flow_model.register_forward_hook(lambda module, inputs, outputs: seen.append(outputs[0].dtype))
    loss, _, extras = forced.compute_loss(batch, refine=True)
    hook.remove()
    assert seen == [torch.bfloat16]  # the network ran under autocast
    assert extras["flow"].dtype == torch.float32 and torch.isfinite(loss)  # the losses in float32
    assert all(p.dtype == torch.float32 for p in forced.flow_model.parameters())


def _sample_copy(root: Path, sample_root: Path, frames: int) -> Path:
    """``root/sequences/06``: the sample's first ``frames`` stereo frames and its calibration, copied."""
    seq = root / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for i in range(frames):
            shutil.copyfile(sample_root / "sequences" / "06" / cam / f"{i:06d}.png", seq / cam / f"{i:06d}.png")
    shutil.copyfile(sample_root / "sequences" / "06" / "calib.txt", seq / "calib.txt")
    return seq


def test_confined_sources_check_every_frame_when_it_is_read(tmp_path, sample_root):
    """The service's adaptation jobs: a frame linked out of the root after the sources were listed is refused by
    the data loader and by the teacher when they open it, the file named."""
    from egomotion.data.kitti import OutsideRootError
    from egomotion.train.teacher import compute_teacher_labels

    root = tmp_path / "root"
    seq = _sample_copy(root, sample_root, 3)
    sources = find_sources([root], ["06"], confine_to=root)
    pairs = build_pairs(sources)
    dataset = StereoPairDataset(sources, pairs, (112, 32), channels=1)
    assert dataset[0]["left0"].shape == (1, 32, 112)  # inside the root: read as before
    outside = tmp_path / "outside.png"
    frame = seq / "image_0" / "000002.png"
    shutil.move(frame, outside)
    frame.symlink_to(outside)  # a valid image, but not the root's
    late = next(k for k, p in enumerate(pairs) if 2 in (p.i0, p.i1))
    with pytest.raises(OutsideRootError, match=r"image_0/000002\.png links outside the data root"):
        dataset[late]
    with pytest.raises(OutsideRootError, match=r"image_0/000002\.png links outside the data root"):
        compute_teacher_labels(sources, pairs, (112, 32))
    unconfined = find_sources([root], ["06"])  # `egomotion train` on one's own data: links are followed
    assert StereoPairDataset(unconfined, build_pairs(unconfined), (112, 32), channels=1)[late]["left0"].numel() > 0
    with pytest.raises(DatasetError, match="links outside the data root"):  # and listing it afterwards refuses it
        find_sources([root], ["06"], confine_to=root)
