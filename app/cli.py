"""``singlelink``: serve the API, run workers, write the OpenAPI spec, migrate, rebuild, demo."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

OPENAPI_PATH = Path("openapi") / "openapi.json"


def openapi_document() -> dict:
    """The OpenAPI document the app serves (no database needed)."""
    from singlelink.app.main import create_app
    from singlelink.app.settings import Settings

    return create_app(Settings(), start_workers=False).openapi()


def openapi_text() -> str:
    return json.dumps(openapi_document(), indent=2, sort_keys=False) + "\n"


def _cmd_openapi(args: argparse.Namespace) -> int:
    text = openapi_text()
    out = Path(args.output)
    if args.check:
        if not out.exists() or out.read_text() != text:
            print(f"{out} is out of date; run `singlelink openapi`", file=sys.stderr)
            return 1
        print(f"{out} is up to date")
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from singlelink.app.auth import dev_key_open_to_network, is_loopback
    from singlelink.app.settings import get_settings

    if not is_loopback(args.host) and dev_key_open_to_network(get_settings()):
        print(
            f"warning: serving on {args.host} with no SINGLELINK_API_KEYS configured: the "
            "development key is accepted from loopback clients only, every other client gets 401",
            file=sys.stderr,
            flush=True,
        )
    uvicorn.run(
        "singlelink.app.main:create_app",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=args.log_level,
        access_log=args.log_level == "debug",
    )
    return 0


def _database():
    from singlelink.app.db import Database
    from singlelink.app.settings import get_settings, resolve_database_url

    settings = get_settings()
    db = Database(resolve_database_url(settings), settings.sqlite_synchronous)
    db.migrate()
    return settings, db


def _cmd_migrate(_args: argparse.Namespace) -> int:
    _, db = _database()
    print(f"schema at head on {db.engine.url.render_as_string(hide_password=True)}")
    return 0


def _shard(text: str) -> tuple[int, int]:
    """``"i/n"`` → ``(i, n)`` with ``0 <= i < n``."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"shard must be i/n, got {text!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"shard must have 0 <= i < n, got {text!r}")
    return i, n


def _stop_on_sigterm() -> None:
    def handler(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _cmd_worker(args: argparse.Namespace) -> int:
    if args.processes < 1:
        print("--processes must be >= 1", file=sys.stderr)
        return 2
    _stop_on_sigterm()
    if args.processes > 1:
        return _run_worker_processes(args.processes, args.threads)
    from singlelink.app.worker import Worker

    settings, db = _database()
    worker = Worker(db, settings, shard=args.shard)
    worker.start(args.threads)
    shard = f", shard {args.shard[0]}/{args.shard[1]}" if args.shard else ""
    print(f"worker running with {args.threads} thread(s){shard}; Ctrl-C stops", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        worker.stop()
    return 0


RESTARTS_PER_MINUTE = 5  # a shard's process dying faster than this stops the supervisor


def _run_worker_processes(count: int, threads: int) -> int:
    """One worker process per shard (each migrates; migrations are safe to run at once). A
    process that dies is restarted (the other shards take its sessions over meanwhile); one
    that keeps dying, or Ctrl-C / SIGTERM, stops them all."""
    cmd = [sys.executable, "-m", "singlelink.app.cli", "worker", "--threads", str(threads)]

    def spawn(i: int) -> subprocess.Popen:
        return subprocess.Popen(cmd + ["--shard", f"{i}/{count}"])

    procs = [spawn(i) for i in range(count)]
    deaths: list[list[float]] = [[] for _ in range(count)]
    code = 0
    try:
        while True:
            time.sleep(0.5)
            for i, p in enumerate(procs):
                if p.poll() is None:
                    continue
                now = time.monotonic()
                deaths[i] = [d for d in deaths[i] if now - d < 60.0] + [now]
                if len(deaths[i]) > RESTARTS_PER_MINUTE:
                    raise _GiveUp(p.returncode or 1)
                print(
                    f"worker shard {i}/{count} exited ({p.returncode}); restarting",
                    file=sys.stderr,
                    flush=True,
                )
                procs[i] = spawn(i)
    except _GiveUp as stop:
        code = stop.code
        print("a worker process keeps exiting; stopping the others", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        p.wait(60)
    return code


class _GiveUp(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


def _cmd_rebuild(args: argparse.Namespace) -> int:
    from singlelink.app import storage
    from singlelink.app.errors import ProblemError
    from singlelink.app.worker import solve_session_once

    settings, db = _database()
    try:
        with db.read() as s:
            key = storage.get_session(s, args.tenant, args.session_id).session_id
    except ProblemError as e:
        print(f"singlelink rebuild: {e.detail} (tenant {args.tenant!r})", file=sys.stderr)
        return 2
    out = solve_session_once(db, key, settings.default_range_sigma)
    with db.read() as s:
        stored = storage.get_estimate(s, key)
    print(json.dumps(out.summary, indent=2))
    if stored is not None:
        same = json.loads(stored.summary_json) == out.summary
        print(f"stored estimate (log_seq {stored.log_seq}) {'matches' if same else 'DIFFERS'}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from singlelink.app.demo import run_demo

    return run_demo(seed=args.seed, data_dir=args.data_dir)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="singlelink", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("serve", help="run the REST service (uvicorn)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--log-level", default="info")
    p.add_argument("--workers", type=int, default=1, help="HTTP worker processes")
    p.set_defaults(func=_cmd_serve)
    p = sub.add_parser("worker", help="run estimation workers only (shared database)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--processes", type=int, default=1, help="worker processes, one shard of sessions each"
    )
    p.add_argument("--shard", type=_shard, default=None, help="i/n: only shard i of n")
    p.set_defaults(func=_cmd_worker)
    p = sub.add_parser("openapi", help="write (or --check) openapi/openapi.json")
    p.add_argument("--output", default=str(OPENAPI_PATH))
    p.add_argument("--check", action="store_true")
    p.set_defaults(func=_cmd_openapi)
    p = sub.add_parser("migrate", help="bring the database schema to the newest migration")
    p.set_defaults(func=_cmd_migrate)
    p = sub.add_parser("rebuild", help="re-estimate a session from its log and compare")
    p.add_argument("session_id", help="the session's id, as the API gives it")
    p.add_argument(
        "--tenant", default="default", help="the tenant owning it (default: %(default)s)"
    )
    p.set_defaults(func=_cmd_rebuild)
    p = sub.add_parser("demo", help="serve on SQLite and replay a simulated two-station drive")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--data-dir", default=None, help="SQLite directory (default: a temp dir)")
    p.set_defaults(func=_cmd_demo)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
