"""User errors on the command line end with one clear line naming the problem and exit code 2, never a traceback."""
from __future__ import annotations

import socket
from pathlib import Path

import pytest

from egomotion.cli import main


def _fails(capsys, argv: list[str]) -> str:
    """Run the CLI in-process; assert a clean user error and return stderr."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse reports bad flags by exiting
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("argv, expected", [
    (["eval", "odometry", "--gt", "missing.txt", "--est", "x"], "missing.txt"),
    (["run", "--data", "/nonexistent", "--sequence", "00", "--out", "OUT"], "/nonexistent"),
    (["train", "--data", "/nonexistent", "--sequences", "00", "--out", "OUT", "--steps", "1"], "/nonexistent"),
    (["report", "--data", "/nonexistent", "--frontend", "classical", "--out", "OUT"], "/nonexistent"),
    (["eval", "flow", "--pred", "a", "--gt", "b"], "not found"),
    (["stream", "--data", "/nonexistent", "--sequence", "06", "--out", "OUT"], "/nonexistent"),
    (["export-onnx"], "--checkpoint"),
    (["model-info", "--checkpoint", "missing.safetensors"], "missing.safetensors"),
])
def test_missing_inputs_name_the_path(capsys, tmp_path, argv, expected):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    err = _fails(capsys, argv)
    assert expected in err


def _a_file(tmp_path: Path) -> Path:
    path = tmp_path / "not-a-folder"
    path.write_text("x")
    return path


@pytest.mark.parametrize("argv", [
    ["run", "--data", "SAMPLE", "--sequence", "06"],
    ["demo"],
    ["train", "--data", "SAMPLE", "--sequences", "06", "--steps", "1"],
    ["report", "--data", "SAMPLE", "--frontend", "classical"],
    ["stream", "--data", "SAMPLE", "--sequence", "06"],
    ["submit", "--data", "SAMPLE", "--sequence", "06"],
    ["export-onnx", "--checkpoint", "missing.safetensors"],
])
def test_out_that_is_a_file_is_refused_before_any_work(capsys, tmp_path, sample_root, argv):
    """Before: the whole sequence ran, then '[Errno 17] File exists' at the end."""
    target = _a_file(tmp_path)
    argv = [str(sample_root) if a == "SAMPLE" else a for a in argv] + ["--out", str(target)]
    err = _fails(capsys, argv)
    assert f"--out: {target} is a file, not a folder" in err


def test_out_under_a_file_is_refused(capsys, tmp_path, sample_root):
    target = _a_file(tmp_path)
    err = _fails(capsys, ["run", "--data", str(sample_root), "--sequence", "06", "--out", str(target / "run")])
    assert f"lies under {target}, which is a file" in err


def test_submit_without_a_server_is_a_clear_error(capsys, tmp_path, sample_root):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = f"http://127.0.0.1:{port}"
    err = _fails(capsys, ["submit", "--server", server, "--data", str(sample_root), "--sequence", "06",
                          "--out", str(tmp_path / "out"), "--quiet"])
    assert f"cannot reach the batch server {server}" in err
    assert not (tmp_path / "out").exists()


def test_submit_with_a_url_without_scheme_is_a_clear_error(capsys, tmp_path, sample_root):
    err = _fails(capsys, ["submit", "--server", "127.0.0.1-no-scheme", "--data", str(sample_root),
                          "--sequence", "06", "--out", str(tmp_path / "out"), "--quiet"])
    assert "cannot reach the batch server 127.0.0.1-no-scheme" in err


def test_depth_size_mismatch_names_the_image_once(capsys, tmp_path):
    import numpy as np

    np.save(tmp_path / "pred.npy", np.ones((10, 10), np.float32))
    np.save(tmp_path / "gt.npy", np.ones((12, 10), np.float32))
    err = _fails(capsys, ["eval", "depth", "--pred", str(tmp_path / "pred.npy"), "--gt", str(tmp_path / "gt.npy"),
                          "--focal", "700", "--baseline", "0.5", "--crop", "none"])
    assert "gt: depth size 10x10 differs from the ground truth's 10x12" in err
    assert "gt: gt:" not in err


@pytest.mark.parametrize("argv", [
    ["run", "--data", "SAMPLE", "--sequence", "06", "--out", "OUT", "--size", "99999x99999"],
    ["train", "--data", "SAMPLE", "--sequences", "06", "--out", "OUT", "--steps", "1", "--size", "99999x99999"],
])
def test_a_huge_size_is_refused_before_allocating(capsys, tmp_path, sample_root, argv):
    """Before: `run --size 99999x99999` allocated ~24 GB and was OOM-killed."""
    argv = [str(sample_root) if a == "SAMPLE" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    err = _fails(capsys, argv)
    assert "size 99999x99999 is too large (at most 4096 pixels on a side)" in err


def test_estimator_options_bound_the_size_for_every_face():
    from egomotion.estimator_options import EstimatorOptions

    assert EstimatorOptions(size="4096x2160").size == "4096x2160"
    with pytest.raises(ValueError, match="too large"):
        EstimatorOptions(size="4097x128")


def test_report_on_a_root_with_nothing_to_evaluate_fails(capsys, tmp_path):
    """Before: exit code 0 and a report holding only the paper's tables when --data pointed at the wrong folder."""
    (tmp_path / "data").mkdir()
    err = _fails(capsys, ["report", "--data", str(tmp_path / "data"), "--frontend", "classical",
                          "--out", str(tmp_path / "report"), "--quiet"])
    assert f"nothing under {tmp_path / 'data'} could be evaluated" in err
    assert "skipped odometry" in err


def test_serve_without_api_keys_generates_a_usable_admin_key(capsys, tmp_path, monkeypatch):
    """Before: `egomotion serve` with no EGOMOTION_API_KEYS (the default) crashed in create_app with
    "'str' object has no attribute 'get_secret_value'"."""
    import argparse

    from service.__main__ import add_service_options, settings_from_args
    from service.app import create_app

    for name in ("EGOMOTION_API_KEYS", "EGOMOTION_ADMIN_API_KEYS", "EGOMOTION_CONFIG_FILE"):
        monkeypatch.delenv(name, raising=False)
    parser = argparse.ArgumentParser()
    add_service_options(parser)
    settings = settings_from_args(parser.parse_args(["--state-dir", str(tmp_path / "state")]))
    key = capsys.readouterr().err.split("EGOMOTION_API_KEY=")[1].split()[0]
    assert settings.keys() == {key: True}
    create_app(settings)  # builds its key ring from the settings


@pytest.mark.parametrize("url, shown", [
    ("garbage://x", "garbage://x: Can't load plugin"),
    ("mysql+nosuchdriver://user:secretpw@db.example/jobs", "mysql+nosuchdriver://user:***@db.example/jobs"),
    ("not a url", "(unparsable)"),
])
def test_serve_with_a_bad_database_url_is_a_clear_error(capsys, tmp_path, monkeypatch, url, shown):
    """Before: a SQLAlchemy traceback from create_engine; the password must not be echoed."""
    monkeypatch.setenv("EGOMOTION_API_KEYS", "test-key-123456")
    err = _fails(capsys, ["serve", "--no-stream", "--state-dir", str(tmp_path / "state"), "--port", "1",
                          "--database-url", url])
    assert "database_url" in err and shown in err
    assert "secretpw" not in err


def test_stream_send_size_is_checked_with_the_settings(capsys, tmp_path, sample_root, monkeypatch):
    """A bad EGOMOTION_SEND_SIZE is a settings error naming it (before: unchecked until the client resized)."""
    from egomotion.settings.streaming import StreamSettings

    assert StreamSettings(send_size="448x128").send_size == "448x128"
    with pytest.raises(ValueError, match="too large"):
        StreamSettings(send_size="99999x99999")
    monkeypatch.setenv("EGOMOTION_SEND_SIZE", "abc")
    err = _fails(capsys, ["stream", "--data", str(sample_root), "--sequence", "06", "--out", str(tmp_path / "s"),
                          "--connect", "tcp/127.0.0.1:1", "--quiet"])
    assert "send_size (EGOMOTION_SEND_SIZE)" in err
