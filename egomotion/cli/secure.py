"""``egomotion secure-zenoh``: the files of a secure streaming deployment (mutual TLS + the fleet's ACL)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import CommandParsers, UserError


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def cmd_secure_zenoh(args: argparse.Namespace) -> int:
    from ..protocol import ProtocolError
    from ..security import pki
    from ..security.acl import fleet_acl
    from ..security.configs import client_config, router_config, write_config

    out = Path(args.out)
    vehicles, workers = _names(args.vehicles), _names(args.workers)
    tls_dir = out / "tls"
    seen_from = Path(args.tls_path) if args.tls_path else tls_dir.resolve()
    try:
        acl = fleet_acl(vehicles, workers)
        if not args.no_certs:
            pki.make_pki(tls_dir, _names(args.router_hosts), [*workers, *vehicles], days=args.days)
        router = router_config(pki.files(seen_from, pki.ROUTER), acl, _names(args.listen) or None,
                               args.rest_port or None)
    except (ProtocolError, ValueError, pki.PkiError) as exc:
        raise UserError(str(exc)) from None
    written = [write_config(out / "router.json5", router,
                            "zenoh router: TLS only, client certificates of the CA required, the fleet's ACL.\n"
                            "Written by `egomotion secure-zenoh`; run it again (same folder) to add vehicles.")]
    for name in [*workers, *vehicles]:
        written.append(write_config(out / "clients" / f"{name}.json5", client_config(pki.files(seen_from, name)),
                                    f"zenoh client {name}: EGOMOTION_ZENOH_CONFIG_FILE=<this file>,\n"
                                    "EGOMOTION_ZENOH_CONNECT=tls/<a name of the router certificate>:7447"))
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
                        help="names and addresses clients reach the router by (its certificate's SANs)")
    secure.add_argument("--listen", default="tls/0.0.0.0:7447", help="router endpoints, tls/ only, comma-separated")
    secure.add_argument("--tls-path", default=None,
                        help="where the configs say the tls/ files are (e.g. /etc/egomotion/tls in a container; "
                             "default: OUT/tls here)")
    secure.add_argument("--rest-port", default="127.0.0.1:8000",
                        help="zenohd REST plugin for the health check, on loopback ('' for none)")
    secure.add_argument("--days", type=int, default=825, help="certificate validity")
    secure.add_argument("--no-certs", action="store_true", help="configs only: bring your own PEM files")
    secure.set_defaults(func=cmd_secure_zenoh)
