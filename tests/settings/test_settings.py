"""One configuration model: defaults < config file < environment < flags, validated at start with clear errors."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import AliasChoices, Field, SecretStr

from egomotion.settings import (EgomotionSettings, SettingsError, ZenohSettings, all_settings_classes, env_names,
                                load_settings)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    """No EGOMOTION_* variable of the machine leaks into these tests."""
    for key in list(os.environ):
        if key.upper().startswith("EGOMOTION_") or key.upper() == "DATABASE_URL":
            monkeypatch.delenv(key)
    yield monkeypatch


class _Demo(ZenohSettings):
    """A settings class of the kind a command defines."""

    port: int = Field(default=8000, ge=0, le=65535)
    token: SecretStr | None = None
    database_url: str | None = Field(default=None,
                                     validation_alias=AliasChoices("database_url", "EGOMOTION_DATABASE_URL",
                                                                   "DATABASE_URL"))


def test_defaults():
    settings = load_settings(ZenohSettings)
    assert settings.log_level == "INFO" and settings.log_json is False
    assert settings.zenoh_connect == [] and settings.zenoh_rx_buffer_size == 8 * 1024 * 1024


def test_priority_defaults_file_env_flags(tmp_path, clean_env):
    config = tmp_path / "egomotion.toml"
    config.write_text('port = 7001\nlog_level = "warning"\nzenoh_connect = ["tcp/file:7447"]\n')
    assert load_settings(_Demo, config).port == 7001  # file over default
    assert load_settings(_Demo, config).log_level == "WARNING"
    clean_env.setenv("EGOMOTION_PORT", "7002")
    settings = load_settings(_Demo, config)
    assert settings.port == 7002  # environment over file
    assert settings.zenoh_connect == ["tcp/file:7447"]  # the file still gives what the environment does not
    assert load_settings(_Demo, config, port=7003, log_level=None).port == 7003  # flag over environment
    assert load_settings(_Demo, config, log_level=None).log_level == "WARNING"  # a None flag is "not given"


def test_json_config_file_and_config_file_env(tmp_path, clean_env):
    config = tmp_path / "egomotion.json"
    config.write_text(json.dumps({"port": 7100, "zenoh_mode": "client"}))
    clean_env.setenv("EGOMOTION_CONFIG_FILE", str(config))
    settings = load_settings(_Demo)
    assert (settings.port, settings.zenoh_mode) == (7100, "client")


def test_lists_from_environment_comma_or_json(clean_env):
    clean_env.setenv("EGOMOTION_ZENOH_CONNECT", "tcp/10.0.0.5:7447, tcp/10.0.0.6:7447")
    assert load_settings(ZenohSettings).zenoh_connect == ["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]
    clean_env.setenv("EGOMOTION_ZENOH_CONNECT", '["tcp/a:1"]')
    assert load_settings(ZenohSettings).zenoh_connect == ["tcp/a:1"]


def test_bad_env_value_names_setting_variable_and_value(clean_env):
    clean_env.setenv("EGOMOTION_ZENOH_RX_BUFFER_SIZE", "-1")
    with pytest.raises(SettingsError) as info:
        load_settings(ZenohSettings)
    message = str(info.value)
    assert "zenoh_rx_buffer_size (EGOMOTION_ZENOH_RX_BUFFER_SIZE)" in message
    assert "greater than or equal to 65535" in message
    assert "from environment EGOMOTION_ZENOH_RX_BUFFER_SIZE='-1'" in message


def test_bad_values_of_other_kinds(clean_env):
    clean_env.setenv("EGOMOTION_LOG_LEVEL", "loud")
    with pytest.raises(SettingsError, match=r"log_level \(EGOMOTION_LOG_LEVEL\): Input should be 'DEBUG'"):
        load_settings(ZenohSettings)
    clean_env.delenv("EGOMOTION_LOG_LEVEL")
    clean_env.setenv("EGOMOTION_ZENOH_LISTEN", '["tcp/a:1"')
    with pytest.raises(SettingsError, match=r"zenoh_listen \(EGOMOTION_ZENOH_LISTEN\): not valid JSON"):
        load_settings(ZenohSettings)
    clean_env.delenv("EGOMOTION_ZENOH_LISTEN")
    clean_env.setenv("EGOMOTION_LOG_JSON", "maybe")
    with pytest.raises(SettingsError, match=r"log_json \(EGOMOTION_LOG_JSON\): Input should be a valid boolean"):
        load_settings(ZenohSettings)


def test_bad_file_value_names_the_file(tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text("port = 70000\n")
    with pytest.raises(SettingsError) as info:
        load_settings(_Demo, config)
    assert "port (EGOMOTION_PORT): Input should be less than or equal to 65535" in str(info.value)
    assert f"config file {config}: port = 70000" in str(info.value)


def test_bad_flag_value_names_the_flag():
    with pytest.raises(SettingsError, match=r"port \(EGOMOTION_PORT\).*\[from flag --port=-5\]"):
        load_settings(_Demo, port=-5)


def test_secrets_are_not_echoed(clean_env):
    clean_env.setenv("EGOMOTION_TOKEN", "s3cret")
    assert load_settings(_Demo, port=None).token.get_secret_value() == "s3cret"
    with pytest.raises(SettingsError) as info:
        load_settings(_Demo, token=["not", "a", "string"])
    assert "token" in str(info.value) and "'***'" in str(info.value)
    assert "s3cret" not in str(info.value)


def test_alias_env_names(clean_env):
    assert env_names(_Demo, "database_url") == ["EGOMOTION_DATABASE_URL", "DATABASE_URL"]
    assert env_names(_Demo, "port") == ["EGOMOTION_PORT"]
    clean_env.setenv("DATABASE_URL", "sqlite:///x.db")
    assert load_settings(_Demo).database_url == "sqlite:///x.db"


def test_config_file_problems(tmp_path):
    with pytest.raises(SettingsError, match="config file not found"):
        load_settings(ZenohSettings, tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("port = \n")
    with pytest.raises(SettingsError, match=f"config file {broken}"):
        load_settings(ZenohSettings, broken)
    yaml = tmp_path / "c.yaml"
    yaml.write_text("port: 1\n")
    with pytest.raises(SettingsError, match="use .toml or .json"):
        load_settings(ZenohSettings, yaml)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(SettingsError, match="expected a table"):
        load_settings(ZenohSettings, listed)


def test_one_file_serves_every_command_but_typos_fail(tmp_path):
    config = tmp_path / "all.toml"
    config.write_text('zenoh_mode = "client"\nlog_level = "DEBUG"\n')
    # the base class has no zenoh_mode: the key belongs to another command and is skipped, not an error
    assert load_settings(EgomotionSettings, config).log_level == "DEBUG"
    config.write_text('zenoh_mdoe = "client"\n')
    with pytest.raises(SettingsError, match="unknown setting.*zenoh_mdoe"):
        load_settings(ZenohSettings, config)


def test_settings_classes_are_found():
    names = {cls.__name__ for cls in all_settings_classes()}
    assert {"EgomotionSettings", "ZenohSettings"} <= names
    assert "_Demo" not in names  # only the project's own modules


# --- docs/configuration.md -----------------------------------------------------------------------------------------

def test_configuration_docs_are_up_to_date():
    proc = subprocess.run([sys.executable, "scripts/gen_config_docs.py", "--check"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_configuration_docs_list_every_setting_with_default_and_env_var():
    spec = importlib.util.spec_from_file_location("gen_config_docs", REPO / "scripts" / "gen_config_docs.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = (REPO / "docs" / "configuration.md").read_text()
    for cls in all_settings_classes():
        for name, field in cls.model_fields.items():
            # documented in the class's own table or, unchanged, in the table of the class it extends
            owner = next(c for c in (cls, *gen._parents(cls)) if name in gen._own_fields(c))
            section = text.split(f"\n### {owner.__name__}\n", 1)[1].split("\n### ", 1)[0]
            row = next((line for line in section.splitlines() if line.startswith(f"| `{name}` |")), None)
            assert row is not None, f"{cls.__name__}.{name} missing from docs/configuration.md"
            assert all(f"`{var}`" in row for var in env_names(cls, name)), row
            assert gen._default(field) in row, row


# --- through the real command line ---------------------------------------------------------------------------------

def _has_command(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def run_cli(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.upper().startswith("EGOMOTION_")}
    return subprocess.run([sys.executable, "-m", "egomotion", *args], cwd=REPO, env={**clean, **env},
                          capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(not _has_command("egomotion.cli.streaming"),
                    reason="egomotion router/worker (egomotion/cli/streaming.py) not written yet")
def test_router_stops_at_start_on_a_bad_env_value():
    proc = run_cli(["router", "--listen", "tcp/127.0.0.1:0"], {"EGOMOTION_ZENOH_RX_BUFFER_SIZE": "-1"})
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "zenoh_rx_buffer_size" in proc.stderr and "EGOMOTION_ZENOH_RX_BUFFER_SIZE" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.skipif(not _has_command("egomotion.cli.streaming"),
                    reason="egomotion router/worker (egomotion/cli/streaming.py) not written yet")
def test_worker_stops_at_start_on_a_bad_config_file_value(tmp_path):
    config = tmp_path / "egomotion.toml"
    config.write_text('behind_policy = "sometimes"\n')
    proc = run_cli(["worker"], {"EGOMOTION_CONFIG_FILE": str(config)})
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "behind_policy (EGOMOTION_BEHIND_POLICY)" in proc.stderr and str(config) in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.skipif(not _has_command("egomotion.cli.serving"),
                    reason="egomotion serve (egomotion/cli/serving.py) not written yet")
def test_serve_stops_at_start_on_a_bad_env_value():
    proc = run_cli(["serve"], {"EGOMOTION_PORT": "http"})
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "port (EGOMOTION_PORT)" in proc.stderr and "Traceback" not in proc.stderr
