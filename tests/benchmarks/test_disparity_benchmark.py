"""``benchmarks.disparity``: the classical disparity against the renders' exact one, per setting."""
from __future__ import annotations

import pytest

from benchmarks.disparity import main


def test_it_prints_each_setting_beside_the_defaults_and_measures_the_pixel_locking(capsys):
    assert main(["--seeds", "0", "--sizes", "224x64", "--set", "classical.disparity_refine_iterations=0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines if line.startswith("224x64")]
    assert [row[2] for row in rows] == ["defaults", "disparity_refine_iterations=0"]
    for row in rows:
        median, mean, valid, locked = float(row[-5]), float(row[-4]), float(row[-2]), float(row[-1])
        assert 0 < median <= mean < 2.0 and 0.5 < valid <= 1.0 and 0.0 < locked < 1.0


def test_a_real_pair_is_measured_against_its_own_ground_truth_at_each_size(shared_data, capsys):
    assert main(["--scene", "kitti2015", "--sizes", "1242x375,448x128", "--set",
                 "classical.disparity_refine_iterations=0"]) == 0
    out = capsys.readouterr().out
    assert "the real kitti2015 pair against its ground truth" in out
    rows = {(row[0], row[2]): [float(v) for v in row[-5:]] for row in (line.split() for line in out.splitlines())
            if row and row[0] in ("1242x375", "448x128")}
    assert len(rows) == 4
    for (size, _), (median, mean, signed, valid, _) in rows.items():
        # the LiDAR disparity is sparse: SGBM covers most of the image, its error is sub-pixel in the median
        assert 0 < median <= mean < 2.0 and abs(signed) < 1.0 and 0.5 < valid <= 1.0
    # at full size SGBM alone is biased low on this pair; the refinement (on by default) takes part of it away
    assert rows[("1242x375", "disparity_refine_iterations=0")][2] < rows[("1242x375", "defaults")][2] < 0


def test_only_the_classical_settings_can_be_varied(capsys):
    with pytest.raises(SystemExit):
        main(["--set", "exact.iterations=2"])
    assert "classical.FIELD=V1,V2 only" in capsys.readouterr().err
