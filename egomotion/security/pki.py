"""A certificate authority and certificates for the streaming plane, made with the ``openssl`` command.

For tests and a first deployment: one CA, a certificate per router (CN = its name, its host names and addresses
as subject alternative names: clients and the other routers check the name they connect to; valid both to serve
and to connect, since linked routers connect to each other), and one client certificate per worker and vehicle
name (CN = the name the ACL knows it by). Keys are EC P-256, written with mode 600. Run again with more names to
add vehicles: an existing CA and existing certificates are kept. A production CA belongs in your own PKI; the
configs only need the PEM paths.
"""
from __future__ import annotations

import ipaddress
import os
import shutil
import subprocess
from pathlib import Path
from typing import Iterable, Mapping

from ..protocol import keys
from .configs import TlsFiles

ROUTER = "router"  # the one router's name (and files) when a deployment has one


class PkiError(RuntimeError):
    """``openssl`` is missing or failed."""


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise PkiError("the openssl command is needed to make certificates (apt-get install openssl), or bring "
                       "your own PEM files")
    proc = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise PkiError(f"openssl {args[0]} failed: {proc.stderr.strip()[-500:]}")


def _san(hosts: Iterable[str]) -> str:
    entries = []
    for host in hosts:
        try:
            ipaddress.ip_address(host)
            entries.append(f"IP:{host}")
        except ValueError:
            entries.append(f"DNS:{host}")
    return ",".join(entries)


def _key(folder: Path, name: str) -> Path:
    path = folder / f"{name}-key.pem"
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", path.name, cwd=folder)
    os.chmod(path, 0o600)
    return path


def files(folder: Path, name: str) -> TlsFiles:
    """The PEM paths of ``name`` (``router`` or a client name) in ``folder``."""
    return TlsFiles(ca=str(folder / "ca.pem"), certificate=str(folder / f"{name}.pem"),
                    private_key=str(folder / f"{name}-key.pem"))


def make_pki(folder: Path, routers: Mapping[str, Iterable[str]], clients: Iterable[str],
             days: int = 825) -> dict[str, TlsFiles]:
    """Make (or complete) the CA, a certificate per router (``routers``: name -> the host names and addresses it is
    reached by) and a certificate per client name.

    Returns the files by name (each router and each client)."""
    clients, routers = list(clients), {name: list(hosts) for name, hosts in routers.items()}
    for name in [*routers, *clients]:
        keys.check_id(name, "certificate name")
    for name in clients:
        if name in routers or name in (ROUTER, "ca"):
            raise ValueError(f"{name!r} is the name of a router's or the CA's own files: choose another")
    if "ca" in routers:
        raise ValueError("'ca' is the name of the CA's own files: choose another router name")
    for name, hosts in routers.items():
        if not hosts:
            raise ValueError(f"router {name!r} needs at least one host name or address for its certificate")
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "ca.pem").is_file():
        _key(folder, "ca")
        _openssl("req", "-x509", "-new", "-key", "ca-key.pem", "-out", "ca.pem", "-days", str(days),
                 "-subj", "/CN=egomotion streaming CA", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=folder)
    out: dict[str, TlsFiles] = {}
    for name, usage, hosts in [*((r, "serverAuth,clientAuth", h) for r, h in routers.items()),
                               *((c, "clientAuth", [c]) for c in clients)]:
        if not (folder / f"{name}.pem").is_file():
            _key(folder, name)
            extensions = folder / f"{name}.ext"
            extensions.write_text(f"subjectAltName={_san(hosts)}\nbasicConstraints=CA:FALSE\n"
                                  f"keyUsage=critical,digitalSignature\nextendedKeyUsage={usage}\n")
            _openssl("req", "-new", "-key", f"{name}-key.pem", "-out", f"{name}.csr", "-subj", f"/CN={name}",
                     cwd=folder)
            _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
                     "-CAcreateserial", "-out", f"{name}.pem", "-days", str(days), "-extfile", extensions.name,
                     cwd=folder)
            for leftover in (extensions, folder / f"{name}.csr"):
                leftover.unlink()
        out[name] = files(folder, name)
    return out
