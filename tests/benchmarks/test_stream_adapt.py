"""benchmarks.stream_adapt's choice of conditions: labels parsed as ``Condition.label`` writes them, a bad clip or
condition refused by the parser, and a ring that leaves no measurable frames refused before any worker starts."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from benchmarks.common import REPO
from benchmarks.stream_adapt import check_ring, load_clip, parse_conditions, run
from egomotion.data.conditions import Condition, ConditionError, wide_conditions


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "benchmarks.stream_adapt", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


def test_condition_labels_parse_back_to_their_conditions_and_bad_ones_are_named():
    every = wide_conditions((1, 2, 3))
    assert parse_conditions(",".join(c.label for c in every)) == every
    assert parse_conditions(" k2 reversed mirrored ") == [Condition(2, mirrored=True, reversed=True)]
    for bad in ("k0", "2", "k1 sideways", "k1 mirrored mirrored", ""):
        with pytest.raises(ValueError, match="write it as k<step>"):
            parse_conditions(bad)
    with pytest.raises(ValueError, match="given twice: k1"):
        parse_conditions("k1,k2,k1")


def test_the_command_line_refuses_an_unknown_clip_and_a_malformed_condition():
    unknown = _cli("--clip", "07")
    assert unknown.returncode == 2 and "--clip: invalid choice: '07'" in unknown.stderr
    malformed = _cli("--conditions", "k1,k2 upside-down")
    assert malformed.returncode == 2 and "'k2 upside-down'" in malformed.stderr


def test_a_ring_that_leaves_no_measured_remainder_stops_the_run_naming_the_condition(sample_root, tmp_path):
    played = load_clip(sample_root, 51, "06", Condition(2), tmp_path / "k2")
    assert len(played.images) == 26 and played.gt.shape == (26, 4, 4) and played.label == "06 k2"
    check_ring(played, 12)  # 14 pairs after the ring: more than 10 m of 06
    with pytest.raises(ConditionError, match="06 k2 has 26 frames: a ring of --adapt-frames 24 leaves 2"):
        check_ring(played, 24)
    # refused before any router or worker starts: the plain clip passes, its k2 condition does not
    with pytest.raises(ConditionError, match="06 k2 has 26 frames: a ring of --adapt-frames 40 leaves 0"):
        run(["--clip", "06", "--data", str(sample_root), "--conditions", "k1,k2", "--adapt-frames", "40"])
