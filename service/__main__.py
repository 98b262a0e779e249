"""``python -m service``: the HTTP API and its executor alone (``egomotion serve`` adds zenoh and a worker)."""
from __future__ import annotations

import argparse
import logging
import secrets
import sys

log = logging.getLogger("service")


def add_service_options(parser: argparse.ArgumentParser) -> None:
    """Flags shared by ``python -m service`` and ``egomotion serve`` (each overrides its EGOMOTION_* setting)."""
    from egomotion.estimator_options import DEVICE_HELP  # pydantic only: keeps --help fast

    parser.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="HTTP port (default 8000)")
    parser.add_argument("--config", default=None, help="settings file (.toml or .json)")
    parser.add_argument("--state-dir", default=None, help="database and results folder (default ./service-data)")
    parser.add_argument("--database-url", default=None, help="SQLAlchemy URL (default SQLite in the state dir)")
    parser.add_argument("--data-root", default=None, help="server-side datasets jobs may name by path")
    parser.add_argument("--models-dir", default=None, help="checkpoints jobs may name")
    parser.add_argument("--executor", default=None, choices=["local", "ray"], help="where jobs run (default local)")
    parser.add_argument("--device", default=None, help=f"where the learned front end runs: {DEVICE_HELP} (default cpu)")
    parser.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    parser.add_argument("--concurrency", type=int, default=None, help="jobs running at once (default 1)")


def _check_database_url(url: str) -> None:
    """A ``SettingsError`` naming ``database_url`` for a URL SQLAlchemy cannot parse or has no driver for
    (instead of a traceback from deep inside ``create_engine``). The password is never echoed."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    from egomotion.settings import SettingsError

    try:
        make_url(url).get_dialect().import_dbapi()  # the driver too (psycopg, pymysql, ...)
    except (ArgumentError, NoSuchModuleError, ImportError) as exc:
        try:
            shown = make_url(url).render_as_string(hide_password=True)
        except ArgumentError:
            shown = "(unparsable)"
        raise SettingsError(f"invalid configuration: database_url (--database-url, EGOMOTION_DATABASE_URL) "
                            f"{shown}: {exc}") from None


def _check_device(device: str) -> None:
    """A ``SettingsError`` at start for a CUDA device this machine does not have (else every job would fail)."""
    if device == "cpu":
        return  # nothing to check, and no torch import at start
    from egomotion.estimator_options import EstimatorOptions, EstimatorOptionsError
    from egomotion.settings import SettingsError

    try:
        EstimatorOptions(device=device).resolved_device()
    except EstimatorOptionsError as exc:
        raise SettingsError(f"invalid configuration: {exc}") from None


def settings_from_args(args: argparse.Namespace):
    """ServiceSettings from defaults < config file < environment < flags; generates a key if none is set."""
    from pydantic import SecretStr

    from egomotion.settings import load_settings
    from egomotion.settings.service import ServiceSettings

    settings = load_settings(
        ServiceSettings, args.config, host=args.host, port=args.port, state_dir=args.state_dir,
        database_url=args.database_url, data_root=args.data_root, models_dir=args.models_dir,
        executor=args.executor, ray_address=args.ray_address, concurrency=args.concurrency, device=args.device,
        log_level=getattr(args, "log_level", None),
    )
    _check_database_url(settings.resolved_database_url)
    _check_device(settings.device)
    if not settings.api_keys and not settings.admin_api_keys:
        key = secrets.token_urlsafe(24)
        # model_copy does not validate: the key must already be the SecretStr the settings hold
        settings = settings.model_copy(update={"admin_api_keys": [SecretStr(key)]})
        # Like a notebook token: shown once on the terminal that started the server, never stored.
        print(f"no EGOMOTION_API_KEYS set: this run's admin key is\n  EGOMOTION_API_KEY={key}", file=sys.stderr)
    return settings


def serve_api(settings, extra_checks=None, on_shutdown=None, zenoh_session=None) -> None:
    """Run uvicorn with the app until interrupted (SIGINT / SIGTERM: running jobs go back to the queue)."""
    import uvicorn

    from .app import create_app

    app = create_app(settings, extra_checks, on_shutdown, zenoh_session)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
                            log_config=None, access_log=False, timeout_graceful_shutdown=30)
    uvicorn.Server(config).run()


def main(argv: list[str] | None = None) -> int:
    from egomotion.logs import configure_logging
    from egomotion.settings import SettingsError

    parser = argparse.ArgumentParser(prog="python -m service", description=__doc__)
    add_service_options(parser)
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(args)
    except SettingsError as exc:
        print(f"service: {exc}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level, settings.log_json)
    serve_api(settings)
    return 0


if __name__ == "__main__":
    sys.exit(main())
