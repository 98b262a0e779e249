"""``egomotion secure-zenoh``: the files of a secure streaming deployment (mutual TLS + the fleet's ACL)."""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from . import CommandParsers, UserError


DEFAULT_PORT = 7447


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


@dataclass(frozen=True)
class RouterSpec:
    """One router of the deployment: its certificate name, the names it is reached by, and the endpoint the
    other routers connect to (its first name, with its port)."""

    name: str
    hosts: list[str]
    endpoint: str


def parse_router(text: str) -> RouterSpec:
    """``NAME=HOST[:PORT][,HOST...]`` (``--router``): the first host, with its port (default 7447), is where the
    deployment's other routers reach this one; every host goes into its certificate."""
    name, sep, rest = text.partition("=")
    entries = _names(rest)
    if not sep or not name.strip() or not entries:
        raise UserError(f"--router {text!r}: expected NAME=HOST[:PORT][,HOST...], e.g. site-a=10.0.0.1,zenoh-a.example.org")
    hosts, port = [], DEFAULT_PORT
    for position, entry in enumerate(entries):
        host, colon, number = entry.rpartition(":")
        if colon and number.isdigit() and host and ":" not in host:  # HOST:PORT (not a bare IPv6 address)
            if position > 0:
                raise UserError(f"--router {text!r}: only the first host may carry a port ({entry!r})")
            entry, port = host, int(number)
        hosts.append(entry)
    return RouterSpec(name.strip(), hosts, f"tls/{hosts[0]}:{port}")


def cmd_secure_zenoh(args: argparse.Namespace) -> int:
    from ..protocol import ProtocolError
    from ..security import pki
    from ..security.acl import fleet_acl
    from ..security.configs import client_config, router_config, write_config

    out = Path(args.out)
    vehicles, workers = _names(args.vehicles), _names(args.workers)
    routers = ([parse_router(text) for text in args.router] if args.router else
               [RouterSpec(pki.ROUTER, _names(args.router_hosts), "")])
    if len({r.name for r in routers}) < len(routers):
        raise UserError(f"--router names a router twice: {[r.name for r in routers]}")
    linked = len(routers) > 1
    tls_dir = out / "tls"
    seen_from = Path(args.tls_path) if args.tls_path else tls_dir.resolve()
    try:
        acl = fleet_acl(vehicles, workers, [r.name for r in routers] if linked else [])
        if not args.no_certs:
            pki.make_pki(tls_dir, {r.name: r.hosts for r in routers}, [*workers, *vehicles], days=args.days)
        # each router connects to those named before it: one link per pair, and gossip tells the rest
        configs = {r.name: router_config(pki.files(seen_from, r.name), acl, _names(args.listen) or None,
                                         args.rest_port or None, [earlier.endpoint for earlier in routers[:i]])
                   for i, r in enumerate(routers)}
    except (ProtocolError, ValueError, pki.PkiError) as exc:
        raise UserError(str(exc)) from None
    header = ("zenoh router{}: TLS only, client certificates of the CA required, the fleet's ACL.\n"
              "Written by `egomotion secure-zenoh`; run it again (same folder) to add vehicles.")
    written = [write_config(out / "routers" / f"{name}.json5" if linked else out / "router.json5", config,
                            header.format(f" {name}" if linked else ""))
               for name, config in configs.items()]
    for name in [*workers, *vehicles]:
        written.append(write_config(out / "clients" / f"{name}.json5", client_config(pki.files(seen_from, name)),
                                    f"zenoh client {name}: EGOMOTION_ZENOH_CONFIG_FILE=<this file>,\n"
                                    "EGOMOTION_ZENOH_CONNECT=tls/<a name of a router's certificate>:7447"))
    for path in written:
        print(f"  wrote {path}", file=sys.stderr)
    if not args.no_certs:
        print(f"  certificates in {tls_dir} (keep the *-key.pem files secret; ca-key.pem off the servers)",
              file=sys.stderr)
    return 0


def register(parsers: CommandParsers) -> None:
    secure = parsers.root.add_parser(
        "secure-zenoh", help="write a secure zenoh deployment: router and client configs (mTLS + ACL), certificates")
    secure.add_argument("--out", required=True, help="folder for router.json5, clients/NAME.json5 and tls/")
    secure.add_argument("--vehicles", required=True, help="vehicle ids, comma-separated (each its certificate CN)")
    secure.add_argument("--workers", default="worker",
                        help="worker certificate names, comma-separated (default: worker, shared by replicas)")
    secure.add_argument("--router-hosts", default="router,localhost,127.0.0.1",
                        help="names and addresses clients reach the router by (its certificate's SANs), for a "
                             "deployment with one router")
    secure.add_argument("--router", action="append", default=[], metavar="NAME=HOST[:PORT][,HOST...]",
                        help="a router of a deployment of several linked routers (repeat for each): its certificate "
                             "name, then the names clients and the other routers reach it by (the first, with its "
                             "port, default 7447, is where the others connect); writes routers/NAME.json5 each")
    secure.add_argument("--listen", default="tls/0.0.0.0:7447", help="router endpoints, tls/ only, comma-separated")
    secure.add_argument("--tls-path", default=None,
                        help="where the configs say the tls/ files are (e.g. /etc/egomotion/tls in a container; "
                             "default: OUT/tls here)")
    secure.add_argument("--rest-port", default="127.0.0.1:8000",
                        help="zenohd REST plugin for the health check, on loopback ('' for none)")
    secure.add_argument("--days", type=int, default=825, help="certificate validity")
    secure.add_argument("--no-certs", action="store_true", help="configs only: bring your own PEM files")
    secure.set_defaults(func=cmd_secure_zenoh)
