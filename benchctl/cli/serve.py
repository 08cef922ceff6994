"""``benchctl serve``: the operator's station in the browser (and its JSON API), on this machine by default.

Binding: 127.0.0.1 unless ``--host`` says otherwise; any other address needs ``--allow-remote`` and a token
(``--token`` or ``BENCHCTL_TOKEN``, 16+ characters) that every request must then carry. Needs the ``web`` extra.
"""

from __future__ import annotations

import argparse
import os
import sys

from benchctl.cli.common import number
from benchctl.errors import EXIT_ABORTED


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--station", metavar="FILE", help="station file (default: the simulated station)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine)")
    p.add_argument("--port", type=number("--port", low=0, high=65535, integer=True), default=8000, help="TCP port (default 8000; 0: any free port)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a --host other than this machine (needs --token)")
    p.add_argument("--token", default=None, help="access token every request must carry (default: "
                   "$BENCHCTL_TOKEN); required with --allow-remote")
    p.add_argument("--runs", default="runs", metavar="DIR", help="where run directories go (default runs/)")
    p.add_argument("--procedures", default="procedures", metavar="DIR",
                   help="the procedures the page offers (default procedures/)")
    p.add_argument("--store", metavar="DB", help="results database (default: results.sqlite in --runs; 'none')")
    p.add_argument("--speed", type=number("--speed", low=0.1, high=1000), default=None, metavar="X",
                   help="simulated station: clock speed-up")


def run(args: argparse.Namespace) -> int:
    err = sys.stderr
    try:
        import uvicorn

        from benchctl.web.app import check_binding, create_app
        from benchctl.web.service import StationService
    except ImportError as exc:
        print(f"benchctl serve: needs the web extra (pip install 'benchctl[web]'): {exc}", file=err)
        return EXIT_ABORTED
    from benchctl.station import StationError, load_station, simulated_station_config

    token = args.token or os.environ.get("BENCHCTL_TOKEN") or None
    try:
        check_binding(args.host, args.allow_remote, token)
        if args.station:
            config = load_station(args.station)
        else:
            config = simulated_station_config(**({"speed": args.speed} if args.speed else {}))
    except (StationError, ValueError) as exc:
        print(f"benchctl serve: {exc}", file=err)
        return EXIT_ABORTED
    store = "default" if args.store is None else (None if args.store == "none" else args.store)
    service = StationService(config, runs_dir=args.runs, procedures_dir=args.procedures, store=store)
    print(f"benchctl serve: station {config.id} on http://{args.host}:{args.port}/"
          + (" (token required)" if token else ""), flush=True)
    uvicorn.run(create_app(service, token), host=args.host, port=args.port, log_level="warning")
    return 0
