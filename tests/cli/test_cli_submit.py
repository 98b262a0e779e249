"""What ``egomotion submit`` prints, against a real ``python -m service`` on loopback: the summary of
``egomotion run`` (the same formatter), its skipped-frame warning and the path-length ratio, and ``--json``."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from egomotion.cli import main
from service_harness import FAST, SAMPLE_DATA_ROOT, USER_KEY, ServiceProcess

FRAMES = 12  # ~13 m of KITTI 06: one 10 m segment fits
CORRUPT = 4
FLAGS = ["--size", FAST["size"], "--hypotheses", str(FAST["hypotheses"]), "--quiet"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    """``ROOT/corrupt``: the sample's first frames with frame 4's left image corrupt, and its ground truth."""
    root = tmp_path_factory.mktemp("submit") / "data"
    source, seq = SAMPLE_DATA_ROOT / "kitti", root / "corrupt" / "sequences" / "06"
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir(parents=True)
        for i in range(FRAMES):
            shutil.copyfile(source / "sequences" / "06" / cam / f"{i:06d}.png", seq / cam / f"{i:06d}.png")
    shutil.copyfile(source / "sequences" / "06" / "calib.txt", seq / "calib.txt")
    (seq / "image_0" / f"{CORRUPT:06d}.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a PNG")
    shutil.copytree(source / "poses", root / "corrupt" / "poses")
    return root


@pytest.fixture(scope="module")
def server(tmp_path_factory, data_root):
    with ServiceProcess(tmp_path_factory.mktemp("service"), env={"EGOMOTION_DATA_ROOT": str(data_root)}) as service:
        yield service


def _printed(capsys, argv: list[str]) -> tuple[list[str], str]:
    assert main(argv) == 0
    captured = capsys.readouterr()
    return captured.out.splitlines(), captured.err


def _without(lines: list[str], out: Path) -> list[str]:
    """The summary below its title, with the output folder named OUT."""
    return [line.replace(str(out.resolve()), "OUT") for line in lines[1:]]


def test_submit_prints_what_run_prints(server, data_root, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("EGOMOTION_API_KEY", USER_KEY)
    data = ["--data", str(data_root / "corrupt"), "--sequence", "06"]
    run, run_err = _printed(capsys, ["run", *data, "--out", str(tmp_path / "run"), *FLAGS])
    submit, submit_err = _printed(capsys, ["submit", "--server", server.url, *data, "--out", str(tmp_path / "submit"),
                                           *FLAGS])
    assert submit[0].startswith(f"sequence 06 of {data_root / 'corrupt'}, {FRAMES} frames, classical front end (job ")
    assert _without(submit, tmp_path / "submit") == _without(run, tmp_path / "run")
    assert "path x" in submit[1] and "t_rel -" not in submit[1]
    warning = f"warning: frame {CORRUPT} skipped: "
    for err in (run_err, submit_err):
        assert warning in err and f"image_0/{CORRUPT:06d}.png" in err
        assert f"{FRAMES - 1} frame pairs" in err and "1 without estimate" in err

    json_run, _ = _printed(capsys, ["run", *data, "--out", str(tmp_path / "run-json"), "--json", *FLAGS])
    json_submit, _ = _printed(capsys, ["submit", "--server", server.url, *data, "--out", str(tmp_path / "submit-json"),
                                       "--json", *FLAGS])
    assert json_submit == json_run and json.loads(json_submit[0])["path_length_ratio"] is not None


def test_submit_explains_a_missing_t_rel(server, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("EGOMOTION_API_KEY", USER_KEY)
    submit, _ = _printed(capsys, ["submit", "--server", server.url, "--data", "corrupt", "--server-path",
                                  "--sequence", "06", "--max-frames", "3", "--out", str(tmp_path / "short"), *FLAGS])
    assert submit[1].startswith("  t_rel -   r_rel -   ATE ")
    assert submit[2].startswith("  no t_rel or r_rel: they are measured over stretches of 10 m or more")


def test_submit_adapt_minutes_needs_the_learned_front_end_before_anything_is_sent(tmp_path, capsys):
    """``--adapt-minutes`` is refused as ``egomotion run`` refuses it, before the server is asked: none listens here,
    so a request would have failed with "cannot reach the batch server"."""
    from service_harness import free_port

    base = ["submit", "--server", f"http://127.0.0.1:{free_port()}", "--data", str(SAMPLE_DATA_ROOT / "kitti"),
            "--sequence", "06", "--out", str(tmp_path / "out")]
    assert main([*base, "--adapt-minutes", "1"]) == 2
    err = capsys.readouterr().err
    assert "--adapt-minutes adapts the learned front end's model: add --frontend learned" in err
    assert "cannot reach" not in err
    assert main([*base, "--frontend", "learned", "--adapt-minutes", "0"]) == 2
    assert "--adapt-minutes must be > 0, got 0" in capsys.readouterr().err
