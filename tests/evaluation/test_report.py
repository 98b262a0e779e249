"""``egomotion report``: on the bundled KITTI 06 sample (plus a KITTI-2015-layout folder made from its
frames) the report's numbers equal those of the individual ``eval`` commands run on the files the
report wrote; the report lays out the paper's tables with our rows; the paper's numbers are the tex's."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from egomotion.cli import main
from egomotion.data.kitti_png import write_disparity_png, write_flow_png
from egomotion.evaluation import paper_tables

LENGTHS = "5,10"
MAX_FRAMES = 12


def _make_kitti2015(training, sample):
    """Two KITTI 2015 style scenes from sample frames (0, 1) and (10, 11), with calibration.

    The "ground truth" here is Farneback flow and StereoBM disparity on the same frames, on a subset of
    pixels: it makes the report's KITTI 2015 path run end to end on real images; the numbers only
    measure agreement with those algorithms, and this test only checks that the report and the eval
    commands agree on them.
    """
    seq = sample / "sequences" / "06"
    p0, p1 = (line.split(":", 1)[1] for line in (seq / "calib.txt").read_text().splitlines()[:2])
    rng = np.random.default_rng(0)
    for sub in ("image_2", "image_3", "flow_occ", "flow_noc", "disp_occ_0", "calib_cam_to_cam"):
        (training / sub).mkdir(parents=True)
    for i, frame in enumerate((0, 10)):
        fid = f"{i:06d}"
        shutil.copy(seq / "image_0" / f"{frame:06d}.png", training / "image_2" / f"{fid}_10.png")
        shutil.copy(seq / "image_0" / f"{frame + 1:06d}.png", training / "image_2" / f"{fid}_11.png")
        shutil.copy(seq / "image_1" / f"{frame:06d}.png", training / "image_3" / f"{fid}_10.png")
        (training / "calib_cam_to_cam" / f"{fid}.txt").write_text(
            f"calib_time: 09-Jan-2012 13:57:47\nP_rect_02:{p0}\nP_rect_03:{p1}\n")
        left = cv2.imread(str(seq / "image_0" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
        nxt = cv2.imread(str(seq / "image_0" / f"{frame + 1:06d}.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(seq / "image_1" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
        flow = cv2.calcOpticalFlowFarneback(left, nxt, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        valid = rng.random(left.shape) < 0.7
        write_flow_png(training / "flow_occ" / f"{fid}_10.png", flow, valid)
        write_flow_png(training / "flow_noc" / f"{fid}_10.png", flow, valid & (rng.random(left.shape) < 0.8))
        disp = cv2.StereoBM_create(64, 15).compute(left, right).astype(np.float32) / 16
        write_disparity_png(training / "disp_occ_0" / f"{fid}_10.png", disp, disp > 1)


def _make_eigen(raw, sample):
    """The first two Eigen test images (drive 0002 frames 69 and 54) as KITTI raw, from sample frames 20
    and 30, with velodyne scans made by back-projecting StereoBM disparity at 2000 pixels (again a
    consistency fixture: it checks the report against `eval depth`, not anyone's accuracy)."""
    seq = sample / "sequences" / "06"
    p0, p1 = (line.split(":", 1)[1] for line in (seq / "calib.txt").read_text().splitlines()[:2])
    date = raw / "2011_09_26"
    drive = date / "2011_09_26_drive_0002_sync"
    for sub in ("image_02/data", "image_03/data", "velodyne_points/data"):
        (drive / sub).mkdir(parents=True)
    (date / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\nR_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02:{p0}\nP_rect_03:{p1}\n"
        f"S_rect_02: 1226 370\n")
    (date / "calib_velo_to_cam.txt").write_text("R: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n")
    P0 = np.array([float(v) for v in p0.split()]).reshape(3, 4)
    fx, cx, cy = P0[0, 0], P0[0, 2], P0[1, 2]
    baseline = -float(p1.split()[3]) / fx
    rng = np.random.default_rng(1)
    for raw_frame, frame in ((69, 20), (54, 30)):
        shutil.copy(seq / "image_0" / f"{frame:06d}.png", drive / "image_02" / "data" / f"{raw_frame:010d}.png")
        shutil.copy(seq / "image_0" / f"{frame + 1:06d}.png", drive / "image_02" / "data" / f"{raw_frame + 1:010d}.png")
        shutil.copy(seq / "image_1" / f"{frame:06d}.png", drive / "image_03" / "data" / f"{raw_frame:010d}.png")
        left = cv2.imread(str(seq / "image_0" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(seq / "image_1" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
        disp = cv2.StereoBM_create(64, 15).compute(left, right).astype(np.float32) / 16
        v, u = np.nonzero(disp > 2)
        pick = rng.choice(len(u), size=2000, replace=False)
        u, v = u[pick].astype(np.float64), v[pick].astype(np.float64)
        z = fx * baseline / disp[v.astype(int), u.astype(int)]
        x, y = (u - cx) * z / fx, (v - cy) * z / fx
        velo = np.stack([z, -x, -y, np.ones_like(z)], axis=1).astype(np.float32)  # camera -> velodyne axes
        velo.tofile(drive / "velodyne_points" / "data" / f"{raw_frame:010d}.bin")


@pytest.fixture(scope="module")
def report(tmp_path_factory, sample_root):
    root = tmp_path_factory.mktemp("data")
    (root / "sequences").mkdir()
    (root / "sequences" / "06").symlink_to(sample_root / "sequences" / "06", target_is_directory=True)
    (root / "poses").mkdir()
    shutil.copy(sample_root / "poses" / "06.txt", root / "poses" / "06.txt")
    _make_kitti2015(root / "training", sample_root)
    _make_eigen(root / "raw", sample_root)
    out = tmp_path_factory.mktemp("report")
    code = main(["report", "--data", str(root), "--frontend", "classical", "--out", str(out), "--max-frames",
                 str(MAX_FRAMES), "--max-images", "2", "--lengths", LENGTHS, "--linear-only", "--panels", "1",
                 "--quiet"])
    assert code == 0
    return root, out, json.loads((out / "report.json").read_text()), (out / "report.md").read_text()


def _eval(capsys, *args) -> dict:
    capsys.readouterr()
    assert main(["eval", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_odometry_numbers_equal_eval_odometry_on_the_written_poses(report, capsys):
    _, out, data, _ = report
    seq = data["odometry"]["classical"]["sequences"]["06"]
    folder = out / "odometry" / "classical" / "06"
    assert len((folder / "poses.txt").read_text().splitlines()) == MAX_FRAMES
    got = _eval(capsys, "odometry", "--gt", str(folder / "gt_poses.txt"), "--est", str(folder / "poses.txt"),
                "--lengths", LENGTHS)
    assert seq["num_segments"] > 0 and seq["t_rel_percent"] is not None
    for key in ("t_rel_percent", "r_rel_deg_per_100m", "num_segments", "ate_rmse_m", "rpe_trans_rmse_m",
                "rpe_rot_rmse_deg", "end_point_drift_m", "path_length_m", "num_poses", "per_length"):
        assert seq[key] == got[key], key
    pooled = data["odometry"]["classical"]["pooled"]
    assert pooled["t_rel_percent"] == seq["t_rel_percent"]  # one sequence: the pooled mean is its mean


def test_flow_numbers_equal_eval_flow_and_eval_inliers(report, capsys):
    root, out, data, _ = report
    flow_dir = out / "kitti2015" / "classical" / "flow"
    assert sorted(p.name for p in flow_dir.iterdir()) == ["000000_10.png", "000001_10.png"]
    got = _eval(capsys, "flow", "--pred", str(flow_dir), "--gt", str(root / "training"))
    ours = data["flow"]["classical"]
    assert got["images"] == ours["images"] == 2
    assert got["all"] == ours["all"] and got["noc"] == ours["noc"]
    inl = _eval(capsys, "inliers", "--kind", "flow", "--mask", str(out / "kitti2015" / "classical" / "inliers"),
                "--pred", str(flow_dir), "--gt", str(root / "training"))
    assert inl["inliers"] == ours["inliers"]
    assert 0.0 < ours["inliers"]["all"]["inlier_fraction"] < 1.0


def test_stereo_depth_numbers_equal_eval_depth_and_eval_inliers(report, capsys):
    root, out, data, _ = report
    ours = data["depth"]["stereo2015"]["classical"]
    camera = data["files"]["kitti2015/classical"]["cameras"]["000000"]
    assert camera["source"].endswith("000000.txt")
    conv = ["--calib", str(root / "training" / "calib_cam_to_cam")]  # focal and baseline per image
    disp_dir = out / "kitti2015" / "classical" / "disp_0"
    got = _eval(capsys, "depth", "--pred", str(disp_dir), "--gt", str(root / "training" / "disp_occ_0"),
                "--cap", "80", "--crop", "garg", *conv)
    assert got["depth"]["garg_cap80"] == ours["depth"]["garg_cap80"]
    assert got["disparity"]["all"] == ours["disparity"]["all"]
    assert got["conversion"]["000001_10"]["focal"] == camera["fx"]
    explicit = _eval(capsys, "depth", "--pred", str(disp_dir), "--gt", str(root / "training" / "disp_occ_0"),
                     "--focal", repr(camera["fx"]), "--baseline", repr(camera["baseline"]))
    assert explicit["depth"]["garg_cap80"] == ours["depth"]["garg_cap80"]  # one calibration in this fixture
    inl = _eval(capsys, "inliers", "--kind", "disparity", "--mask", str(out / "kitti2015" / "classical" / "inliers"),
                "--pred", str(disp_dir), "--gt", str(root / "training" / "disp_occ_0"), "--cap", "80", *conv)
    assert inl["depth"]["nocrop_cap80"] == ours["depth"]["nocrop_cap80"]
    assert inl["depth"]["nocrop_cap80_inliers"] == ours["depth"]["nocrop_cap80_inliers"]
    assert inl["disparity"]["inliers"] == ours["disparity"]["inliers"]


def test_eigen_numbers_equal_eval_depth(report, capsys):
    _, out, data, md = report
    ours = data["depth"]["eigen"]["classical"]
    assert ours["images"] == 2
    got = _eval(capsys, "depth", "--pred", str(out / "eigen" / "classical" / "pred_depths.npz"),
                "--gt", str(out / "eigen" / "gt_depths.npz"), "--pred-kind", "depth", "--gt-kind", "depth",
                "--cap", "50,80")
    assert got["depth"]["garg_cap50"] == ours["depth"]["garg_cap50"]
    assert got["depth"]["garg_cap80"] == ours["depth"]["garg_cap80"]
    assert ours["depth"]["garg_cap50"]["pixels"] < ours["depth"]["garg_cap80"]["pixels"]
    assert "eigen, Garg crop, 50 m cap, 2 images" in md


def test_report_lays_out_the_paper_tables_with_our_rows(report):
    _, out, data, md = report
    for label in ("tab:pose_eval", "tab:pose-ablation", "tab:flow", "tab:inlier_only_flow", "tab:depth",
                  "tab:inlier_only_depth", "tab:network_size"):
        assert f"`{label}`" in md, label
    assert "| DVSO (paper) | 0.71 | 0.24 |" in md
    assert "| Ours (paper) | 10.66 | 19.74 | 45.84% | 54.19% |" in md
    ours_06 = data["odometry"]["classical"]["sequences"]["06"]
    assert f"{ours_06['t_rel_percent']:.2f}" in md.split("**Classical (SGBM + DIS)** (this run)")[1].split("\n")[0]
    epe = data["flow"]["classical"]["noc"]["epe"]
    assert f"**Classical (SGBM + DIS)** (this run) | {epe:.2f} |" in md
    assert "stereo2015, Garg crop, 80 m cap, 2 images" in md
    assert "0 (no learned parameters)" in md
    assert data["model_size"]["architecture"]["total_params"] > 0
    assert "eigen" not in data["skipped"] and data["skipped"]["ablation"]
    for fig in data["figures"]:
        assert Path(fig["path"]).is_file(), fig
    for link in re.findall(r"!\[[^]]*\]\(([^)]+)\)", md):  # report.md links images relative to OUT
        assert (out / link).is_file(), link
    assert (out / "figures" / "trajectory_06.png").is_file()
    assert any("panel_classical_kitti2015" in f["path"] for f in data["figures"])
    assert data["paper"]["tab:flow"]["rows"][0]["values"]["epe_noc"] == 10.66


def test_report_refuses_bad_input(tmp_path, capsys):
    assert main(["report", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "data root not found" in capsys.readouterr().err
    assert main(["report", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--frontend", "learned"]) == 2
    assert "--checkpoint" in capsys.readouterr().err


# ---------------------------------------------------------------------- the paper's numbers, from the tex


def _tex_number(cell: str):
    cell = re.sub(r"\\textbf\{([^}]*)\}", r"\1", cell).replace("\\%", "").replace("%", "").replace(",", "").strip()
    cell = cell.rstrip("\\").strip()
    if cell == "-":
        return None
    try:
        return float(cell)
    except ValueError:
        return "text"


def _tex_table_lines(tex: str, label: str) -> list[list]:
    end = tex.index(f"\\label{{{label}}}")
    start = tex.rindex("\\begin{tabular}", 0, end)
    body = tex[start:tex.index("\\end{tabular}", start)]
    lines = []
    for line in body.split("\\\\"):
        if "&" not in line:
            continue
        values = [_tex_number(c) for c in line.split("&")[1:]]
        numbers = [v for v in values if v != "text"]
        if numbers:  # header lines hold text only; a row of "-" is a row
            lines.append(numbers)
    return lines


@pytest.mark.parametrize("table", list(paper_tables.TABLES.values()), ids=lambda t: t.label)
def test_paper_tables_match_the_tex(table, shared_data):
    tex_path = shared_data.parent / "paper" / "robustness-meets-deep-learning.tex"
    if not tex_path.is_file():
        pytest.skip(f"paper source not at {tex_path}")
    lines = _tex_table_lines(tex_path.read_text(), table.label)
    rows = list(table.rows)
    if table.label.startswith("tab:pose"):  # two halves, each with every row
        assert len(lines) == 2 * len(rows)
        split = len(lines[0])
        columns = [table.columns[:split], table.columns[split:]]
        expected = [[r.values[c] for c in cols] for cols in columns for r in rows]
    else:
        expected = [[r.values[c] for c in table.columns] for r in rows]
    assert lines == expected


def test_learned_report_has_ablation_rows_and_checkpoint_sizes(tmp_path, sample_root, capsys):
    """Two (untrained, differently seeded) checkpoints: the refinement ablation and model-size rows appear."""
    import torch

    from egomotion.models.checkpoint import save_checkpoint
    from egomotion.models.networks import Networks, count_parameters

    paths = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        nets = Networks.build()
        paths.append(tmp_path / f"seed{seed}.ckpt")
        save_checkpoint(paths[-1], nets)
    out = tmp_path / "out"
    assert main(["report", "--data", str(sample_root), "--frontend", "learned", "--checkpoint", str(paths[0]),
                 "--checkpoint-no-refinement", str(paths[1]), "--out", str(out), "--max-frames", "2",
                 "--linear-only", "--panels", "0", "--quiet"]) == 0
    data = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    assert list(data["variants"]) == ["classical", "learned", "learned_no_refinement"]
    assert "ablation" not in data["skipped"]
    for key in ("classical", "learned", "learned_no_refinement"):
        seq = data["odometry"][key]["sequences"]["06"]
        assert seq["num_poses"] == 2
        got = _eval(capsys, "odometry", "--gt", seq["files"]["gt_poses"], "--est", seq["files"]["poses"])
        assert got["ate_rmse_m"] == seq["ate_rmse_m"]
    ablation = md.split("`tab:pose-ablation`")[1].split("## ")[0]
    assert "Ours (no refinement) (paper)" in ablation
    assert "**Ours, learned** (this run)" in ablation and "**Ours, learned, no refinement** (this run)" in ablation
    size = data["model_size"]["checkpoints"]["learned"]
    assert size["total_params"] == count_parameters(nets.flow) + count_parameters(nets.disparity)
    assert f"| **Ours, learned** (this run) | {size['total_params']:,} |" in md
    assert data["variants"]["learned"]["model_id"] != data["variants"]["learned_no_refinement"]["model_id"]
