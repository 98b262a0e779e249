"""``benchmarks.disparity``: the classical disparity against the renders' exact one, per setting."""
from __future__ import annotations

import pytest

from benchmarks.disparity import main


def test_it_prints_each_setting_beside_the_defaults_and_measures_the_pixel_locking(capsys):
    assert main(["--seeds", "0", "--sizes", "224x64", "--set", "classical.disparity_refine_iterations=1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split() for line in lines if line.startswith("224x64")]
    assert [row[2] for row in rows] == ["defaults", "disparity_refine_iterations=1"]
    for row in rows:
        median, mean, valid, locked = float(row[-5]), float(row[-4]), float(row[-2]), float(row[-1])
        assert 0 < median <= mean < 2.0 and 0.5 < valid <= 1.0 and 0.0 < locked < 1.0


def test_only_the_classical_settings_can_be_varied(capsys):
    with pytest.raises(SystemExit):
        main(["--set", "exact.iterations=2"])
    assert "classical.FIELD=V1,V2 only" in capsys.readouterr().err
