"""Test harness: a throwaway PostgreSQL server on loopback (initdb + pg_ctl in a temporary folder).

Not a test module; imported by ``tests/service/test_service_postgres.py``. The server binaries come from the machine
(Debian's ``postgresql`` package; ``.ci/run`` installs it where it is missing): without them the tests that
need the server are skipped, naming what is missing. PostgreSQL refuses to run as root, so under root the
server runs as the ``postgres`` system user that the package creates.
"""
from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from service_harness import free_port

USER = "egomotion"


def server_binaries() -> Path | None:
    """The folder holding ``initdb``, ``pg_ctl`` and ``postgres``: on PATH, else Debian's versioned folder."""
    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[4]))
    return Path(candidates[-1]).parent if candidates else None


def unavailable_reason() -> str | None:
    """Why no test server can start here, or None when one can."""
    if server_binaries() is None:
        return "no PostgreSQL server binaries (initdb) on this machine: .ci/run installs Debian's postgresql"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root without a 'postgres' user to run the server as (PostgreSQL refuses root)"
        if not shutil.which("runuser"):
            return "running as root without runuser to start the server as 'postgres'"
    return None


class PostgresServer:
    """``with PostgresServer() as url:`` a SQLAlchemy URL of a fresh, empty database; stopped and deleted after."""

    def __init__(self, binaries: Path) -> None:
        self.binaries = binaries
        root = os.geteuid() == 0
        # under root the server's user must reach its folder: /tmp, not a private TMPDIR
        self.folder = Path(tempfile.mkdtemp(prefix="egomotion-pg-", dir="/tmp" if root else None))
        self.data = self.folder / "data"
        self.port = free_port()
        self.url = f"postgresql+psycopg://{USER}@127.0.0.1:{self.port}/postgres"
        self._as: list[str] = []
        if root:  # initdb and postgres refuse root
            owner = pwd.getpwnam("postgres")
            os.chown(self.folder, owner.pw_uid, owner.pw_gid)
            self._as = ["runuser", "-u", "postgres", "--"]

    def _run(self, tool: str, *args: str) -> None:
        command = [*self._as, str(self.binaries / tool), *args]
        done = subprocess.run(command, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise RuntimeError(f"{tool} failed ({done.returncode}): {done.stdout}{done.stderr}")

    def __enter__(self) -> str:
        # trust on loopback, no fsync: a test database, thrown away afterwards
        try:
            self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", USER, "-E", "UTF8", "--no-sync")
            self._run("pg_ctl", "-D", str(self.data), "-l", str(self.folder / "server.log"), "-w", "-t", "60",
                      "-o", f"-h 127.0.0.1 -p {self.port} -k {self.folder} -F", "start")
        except Exception as error:  # __exit__ does not run when __enter__ fails: stop and clean up here
            log = self.log_tail()
            self.__exit__(None, None, None)
            raise RuntimeError(f"{error}\nserver log:\n{log}") from error
        return self.url

    def __exit__(self, *exc) -> None:
        try:
            if (self.data / "postmaster.pid").exists():  # running (or left by a start that failed half-way)
                self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return (self.folder / "server.log").read_text(errors="replace")[-chars:]
        except OSError:
            return "(no log)"
