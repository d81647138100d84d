"""``python -m host`` (= ``lsctl host``): serve the REST API with uvicorn.

Flags beat ``LSCTL_*`` environment variables, which beat the config file.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from host.core.config import Settings

__all__ = ["main", "serve", "warm_up"]


def warm_up(app: object | None = None) -> None:
    """Import what requests will need, build the routes' request-time state
    (:func:`host.api.warm.warm_routes`), then move every object so far out of the
    garbage collector's view (``gc.freeze``).

    A full collection that walks pandas, numpy and pydantic's objects took 140 ms
    in the middle of a move request; after this, collections see only what
    requests allocate.
    """
    import gc
    import importlib

    if app is not None:
        from host.api.warm import warm_routes

        warm_routes(app)

    for name in (
        "common.models",
        "common.profiles",
        "common.shapers",
        "pipelines.io",
        "pipelines.metrics",
    ):  # pipelines: pandas, for the metrics of every move
        importlib.import_module(name)
    gc.collect()
    gc.freeze()


def serve(settings: Settings) -> None:
    """Run the host until SIGINT/SIGTERM (one process, no worker fork).

    Parameters
    ----------
    settings : host.core.config.Settings
    """
    import uvicorn

    from host.api.main import create_app

    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    from host import trace

    app = create_app(settings)
    # The server's own threads get settings.rt_priority (host.priority) once Zenoh's
    # exist; an app built in a test process leaves that process's threads alone.
    app.state.command_priority = True
    warm_up(app)
    trace.install()
    sys.setswitchinterval(settings.switch_interval_us * 1e-6)
    uvicorn.run(
        app,
        host=settings.bind_host,
        port=settings.port,
        log_level=settings.log_level,
        access_log=False,
        timeout_graceful_shutdown=3,
    )


def main(argv: list[str] | None = None) -> int:
    """Parse flags, load settings, serve. Returns the exit code."""
    from common.errors import LsctlError
    from host.core.config import load_settings

    parser = argparse.ArgumentParser(prog="python -m host", description=__doc__)
    parser.add_argument("--config", help="YAML settings file (LSCTL_CONFIG)")
    parser.add_argument("--bind", dest="bind_host", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="HTTP port (default 8000)")
    parser.add_argument("--zenoh", help="Zenoh endpoint(s) to connect to, comma-separated")
    parser.add_argument("--data-dir", help="registry, runs and reports live here")
    parser.add_argument("--host-id", help="id of this host's liveliness token")
    parser.add_argument("--log-level", help="debug | info | warning")
    parser.add_argument("--zenoh-config", help="Zenoh JSON5 file to start from (TLS, ACL)")
    args = parser.parse_args(argv)
    try:
        settings = load_settings(
            args.config,
            bind_host=args.bind_host,
            port=args.port,
            zenoh=args.zenoh,
            data_dir=args.data_dir,
            host_id=args.host_id,
            log_level=args.log_level,
            zenoh_config=args.zenoh_config,
        )
    except LsctlError as err:
        print(f"error: {err.message}", file=sys.stderr)
        return 2
    serve(settings)
    return 0


if __name__ == "__main__":
    sys.exit(main())
