"""``bevbench ui``: the MLflow UI on 127.0.0.1 for the project's tracking URI."""
from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "ui",
        help="start the MLflow UI (127.0.0.1) for the project's tracking URI and print its address",
        description="Starts `mlflow ui` on 127.0.0.1 over the tracking store the sweeps and trainings use "
        "(--tracking-uri > $MLFLOW_TRACKING_URI > sqlite:///<cwd>/mlflow.db). Ctrl-C or SIGTERM stops it and every "
        "process it started within 10 s; MLflow's job execution (not needed to browse runs) is off, so it idles "
        "at almost no CPU. For an http(s) tracking URI (a shared MLflow server) nothing is started: that server already is the UI.",
    )
    p.add_argument("--port", type=int, default=5000, help="TCP port on 127.0.0.1 (default 5000)")
    p.add_argument("--tracking-uri", help="MLflow tracking URI")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os
    import socket
    import sys

    from bevbench import proctree
    from bevbench.config import Config
    from bevbench.errors import BevbenchError
    from bevbench.sweep import resolve_tracking_uri

    uri = resolve_tracking_uri(args.tracking_uri, Config())
    if uri.startswith(("http://", "https://")):
        print(f"MLflow UI: {uri} (a tracking server; nothing to start)", flush=True)
        return 0
    if not 0 < args.port < 65536:
        raise BevbenchError(f"port {args.port} out of range 1-65535", field="--port")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        if sock.connect_ex(("127.0.0.1", args.port)) == 0:
            raise BevbenchError(f"port {args.port} on 127.0.0.1 is already in use; choose another", field="--port")
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", "127.0.0.1",
           "--port", str(args.port), "--workers", "1"]
    # the job runner (huey consumers, ~7 % of a core each while idle) serves MLflow's GenAI jobs, not the runs' pages
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    started = lambda _proc: print(f"MLflow UI: http://127.0.0.1:{args.port} (tracking URI {uri}); Ctrl-C stops it", flush=True)  # noqa: E731
    return proctree.serve(cmd, env=env, on_start=started)  # ends the whole tree, orphans included
