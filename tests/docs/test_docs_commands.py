"""Every ``egomotion COMMAND --flag`` written in README.md and docs/*.md exists in the real parser."""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from egomotion.cli import build_parser

REPO = Path(__file__).resolve().parents[2]


def _commands() -> dict[str, set[str]]:
    """'run' -> its option strings, 'eval odometry' -> ..., from the parser itself."""
    found: dict[str, set[str]] = {}

    def walk(parser: argparse.ArgumentParser, prefix: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, f"{prefix} {name}".strip())
        if prefix:
            found[prefix] = {s for a in parser._actions for s in a.option_strings}

    walk(build_parser(), "")
    return found


def _documented_calls() -> list[tuple[str, str, str]]:
    """(file:line, command, the text after it up to the end of the code span / comment / table cell)."""
    calls = []
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        text = path.read_text().replace("\\\n", " ")  # shell line continuations
        for number, line in enumerate(text.splitlines(), 1):
            for match in re.finditer(r"egomotion\s+(eval\s+[a-z]+|[a-z][a-z-]*)", line):
                rest = re.split(r"`|#|\|\s|\(", line[match.end():], maxsplit=1)[0]
                calls.append((f"{path.name}:{number}", re.sub(r"\s+", " ", match.group(1)), rest))
    return calls


def test_documented_flags_exist():
    commands = _commands()
    calls = [c for c in _documented_calls() if c[1] in commands]
    assert len(calls) > 20  # the scan found the docs' command lines
    missing = [f"{where}: egomotion {cmd} {flag}" for where, cmd, rest in calls
               for flag in re.findall(r"(?<![\w-])--[a-z0-9][a-z0-9-]*", rest) if flag not in commands[cmd]]
    assert not missing, "documented flags the CLI does not have:\n" + "\n".join(missing)


def test_documented_eval_subcommands_exist():
    commands = _commands()
    documented = {cmd for _, cmd, _ in _documented_calls() if cmd.startswith("eval ")}
    assert documented and documented <= set(commands), documented - set(commands)


def test_documented_checkpoints_are_what_train_writes():
    """The trainer writes last.ckpt; a doc naming another trainer output would send users to a missing file."""
    trainer = (REPO / "egomotion" / "train" / "trainer.py").read_text()
    assert '"last.ckpt"' in trainer
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        text = path.read_text()
        assert "best.safetensors" not in text and "best.ckpt" not in text, path.name


def _git_ignores(path: str, documented: str) -> None:
    """docs/deployment.md mentions ``documented`` and git ignores ``path`` (nothing secret gets committed)."""
    import shutil
    import subprocess

    import pytest

    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    assert documented in (REPO / "docs" / "deployment.md").read_text()
    result = subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO, timeout=30)
    assert result.returncode == 0, f"{path} is not in .gitignore"


def test_the_env_file_with_api_keys_is_never_committed():
    """docs/deployment.md puts API keys in docker/.env and says it is not committed: git must ignore it."""
    _git_ignores("docker/.env", "docker/.env")


def test_the_secure_zenoh_folder_with_private_keys_is_never_committed():
    """docs/deployment.md has `egomotion secure-zenoh` write keys into docker/secure: git must ignore them."""
    _git_ignores("docker/secure/tls/ca-key.pem", "--out docker/secure")
