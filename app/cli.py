"""``singlelink``: solve a drive from files, serve the API, run workers, write the OpenAPI spec,
migrate, rebuild, demo.

``singlelink solve VO RANGES STATIONS --out world.tum --report report.json`` solves one drive
offline (see :mod:`singlelink.factors.solve_files`); the other commands run the service.
Expected errors (unreadable or malformed files, bad arguments, database errors) print one line,
``singlelink <command>: error: <message>``, on stderr and exit with status 2
(``SINGLELINK_TRACEBACK=1`` also prints the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from importlib import metadata
from pathlib import Path
from typing import Any, NoReturn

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
        access_log=args.log_level in ACCESS_LOG_LEVELS,
        # open event streams never end by themselves: a stop waits this long, then closes them
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
    )
    return 0


LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")
GRACEFUL_SHUTDOWN_S = 5  # seconds a stopping server waits for open requests (event streams)
ACCESS_LOG_LEVELS = ("info", "debug", "trace")  # uvicorn logs each request at info


class CommandError(Exception):
    """An expected failure of a command: printed as one line, exit status 2."""


def _database(*, create: bool = True) -> tuple[Any, Any]:
    """The settings and the migrated database. ``create=False`` (commands that only read):
    a SQLite database that does not exist is an error, and nothing is created."""
    from sqlalchemy import make_url

    from singlelink.app.db import Database
    from singlelink.app.settings import get_settings, resolve_database_url

    settings = get_settings()
    url = resolve_database_url(settings, create_dir=create)
    if not create:
        parsed = make_url(url)
        path = parsed.database
        if parsed.get_backend_name() == "sqlite" and path and path != ":memory:":
            if not Path(path).is_file():
                raise CommandError(
                    f"no database at {path} (set SINGLELINK_DATA_DIR or SINGLELINK_DATABASE_URL, "
                    "or create one with `singlelink migrate`)"
                )
    db = Database(url, settings.sqlite_synchronous)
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
        raise CommandError("--processes must be >= 1")
    _stop_on_sigterm()
    logging.basicConfig(level=args.log_level.upper(), format="%(name)s %(levelname)s %(message)s")
    if args.processes > 1:
        return _run_worker_processes(args.processes, args.threads, args.log_level)
    from singlelink.app.worker import Worker

    metrics = None
    if args.metrics_port is not None:
        from prometheus_client import start_http_server

        from singlelink.app.metrics import Metrics

        metrics = Metrics()
    settings, db = _database()
    worker = Worker(db, settings, shard=args.shard, metrics=metrics, elastic=args.shard is None)
    if metrics is not None:
        metrics.watch(db)
        start_http_server(args.metrics_port, addr="127.0.0.1", registry=metrics.registry)
    worker.start(args.threads)
    shard = f", shard {args.shard[0]}/{args.shard[1]}" if args.shard else ", elastic"
    print(f"worker running with {args.threads} thread(s){shard}; Ctrl-C stops", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        worker.stop()
    return 0


RESTARTS_PER_MINUTE = 5  # a shard's process dying faster than this stops the supervisor


def _run_worker_processes(count: int, threads: int, log_level: str = "warning") -> int:
    """``count`` elastic worker processes (each migrates; migrations are safe to run at once).
    A process that dies is restarted (the live workers take its sessions over meanwhile); one
    that keeps dying, or Ctrl-C / SIGTERM, stops them all."""
    cmd = [sys.executable, "-m", "singlelink.app.cli", "worker", "--threads", str(threads)]
    cmd += ["--log-level", log_level]

    def spawn(i: int) -> subprocess.Popen:
        return subprocess.Popen(cmd)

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
                    f"worker process {i + 1} of {count} exited ({p.returncode}); restarting",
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

    settings, db = _database(create=False)
    try:
        with db.read() as s:
            key = storage.get_session(s, args.tenant, args.session_id).session_id
    except ProblemError as e:
        raise CommandError(f"{e.detail} (tenant {args.tenant!r})") from None
    with _StatusLine(f"rebuild: re-estimating {args.session_id}", enabled=True):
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


class _StatusLine:
    """``singlelink <command>: <what> ... 3 s`` on stderr, refreshed while a long call runs
    (from one second on, on a terminal only); cleared at the end."""

    def __init__(self, what: str, enabled: bool) -> None:
        self._what = what
        self._enabled = enabled and sys.stderr.isatty()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._shown = False

    def _run(self) -> None:
        start = time.monotonic()
        if self._done.wait(1.0):
            return
        frames = "|/-\\"
        i = 0
        while not self._done.is_set():
            elapsed = time.monotonic() - start
            sys.stderr.write(f"\rsinglelink {self._what} {frames[i % 4]} {elapsed:.0f} s")
            sys.stderr.flush()
            self._shown = True
            i += 1
            self._done.wait(0.25)

    def __enter__(self) -> _StatusLine:
        if self._enabled:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
        if self._shown:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()


def _cmd_solve(args: argparse.Namespace) -> int:
    from singlelink.factors.session import solve_session
    from singlelink.factors.solve_files import FileSolution, plot_solution, read_session_inputs
    from singlelink.factors.trajectory_io import read_trajectory, trajectory_format

    if args.out is not None:  # a bad extension fails before the solve
        trajectory_format(args.out, args.out_format, reading=False)
    if args.plot is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CommandError("--plot needs matplotlib: pip install 'singlelink[plot]'") from None
    inputs = read_session_inputs(
        args.vo, args.ranges, args.stations, vo_format=args.format, vo_times=args.vo_times
    )
    truth = None
    if args.truth is not None:
        truth = read_trajectory(args.truth, args.truth_format, times=args.truth_times)
    what = f"solve: {len(inputs.times)} keyframes, {len(inputs.ranges)} ranges"
    with _StatusLine(what, enabled=not args.quiet):
        result = solve_session(
            inputs.times,
            inputs.poses_n,
            inputs.ranges,
            inputs.stations_w,
            sigma_range=args.sigma_range,
            sigma_fraction=args.sigma_fraction,
            vo_fraction=args.vo_fraction,
            bias=args.bias,
            robust=not args.no_robust,
            covariances=not args.no_covariances,
            calibrate_noise=not args.no_calibrate,
        )
    solution = FileSolution(inputs, result)
    report = solution.report(truth)
    if args.report is not None:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    if args.plot is not None:
        plot_solution(solution, args.plot, truth)
    if result.status != "resolved":
        print(
            f"singlelink solve: {result.status}: {result.message}; no world trajectory",
            file=sys.stderr,
        )
        return 1
    written = ""
    if args.out is not None:
        fmt = solution.write_trajectory(args.out, args.out_format, times_path=args.out_times)
        written = f", {fmt.upper()} trajectory in {args.out}"
    ate = report.get("ate")
    ate_text = f"; ATE rmse {ate['rmse']:.3f} m over {ate['n']} poses" if ate and ate["n"] else ""
    if not args.quiet:
        print(
            f"{result.status}: {result.message} ({len(inputs.times)} keyframes{written}){ate_text}"
        )
    return 0


def _version() -> str:
    try:
        return metadata.version("singlelink")
    except metadata.PackageNotFoundError:  # running from a source tree that is not installed
        return "unknown"


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default in --help, unless it has none (``None``, a flag's ``False``)
    or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or action.default is False or "default" in text:
            return text
        return super()._get_help_string(action) or text


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, ``<prog>: error: <message>`` (exit 2), not the usage text."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _one_line(exc: BaseException) -> str:
    """An expected error's message on one line (OSError: 'reason: file')."""
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.strerror}: {exc.filename}" if exc.filename else exc.strerror
    else:
        orig = getattr(exc, "orig", None)  # SQLAlchemy wraps the driver's error
        text = str(orig if orig is not None else exc) or type(exc).__name__
    return " ".join(text.split()) if "\n" not in text else text.strip().splitlines()[0]


def build_parser() -> argparse.ArgumentParser:
    """The ``singlelink`` argument parser (every command's options, with defaults in --help)."""
    fmt = _HelpFormatter
    parser = _Parser(
        prog="singlelink",
        description="Positioning from stereo VO and single-link ranges: solve a drive from "
        "files, or run the REST service. Expected errors print one line, 'singlelink <command>: "
        "error: <message>', and exit with status 2.",
        formatter_class=fmt,
    )
    parser.add_argument(
        "--version", action="version", version=f"%(prog)s {_version()}", help="print the version"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_solve(sub)
    _add_service_commands(sub)
    _add_maintenance_commands(sub)
    return parser


def _add_solve(sub: Any) -> None:
    """``singlelink solve``: a drive from files."""
    fmt = _HelpFormatter
    p = sub.add_parser(
        "solve",
        help="solve a drive from files: VO poses in N, ranges, stations -> world trajectory",
        description="Solve one drive offline: VO keyframe poses in N, single-link ranges and "
        "station coordinates in W give the world trajectory, a JSON report and a plot. "
        "Trajectory formats (by extension or option): .tum (t x y z qx qy qz qw), .kitti (12 "
        "numbers of [R|t] a line, times in a separate file), .csv (t,x,y,yaw); .txt is TUM or "
        "KITTI by its column count. Ranges CSV: t,station_id,range_m[,sigma_m]; stations CSV: "
        "station_id,x,y (or YAML). Exit status: 0 resolved, 1 not resolved (ambiguous or "
        "no_fix; the report is still written), 2 bad input.",
        formatter_class=fmt,
    )
    p.add_argument("vo", help="VO keyframe poses in N (x m, y m, yaw rad; times in s)")
    p.add_argument("ranges", help="ranges CSV: t,station_id,range_m[,sigma_m]")
    p.add_argument("stations", help="stations CSV (station_id,x,y in W, m) or YAML")
    p.add_argument(
        "--format", choices=("tum", "kitti", "csv"), default=None,
        help="format of the VO file (default: from its extension)",
    )  # fmt: skip
    p.add_argument("--vo-times", default=None, help="times file of a KITTI VO file (s a line)")
    p.add_argument("--out", default=None, help="world trajectory to write (.tum, .kitti, .csv)")
    p.add_argument(
        "--out-format", choices=("tum", "kitti", "csv"), default=None,
        help="format of --out (default: from its extension)",
    )  # fmt: skip
    p.add_argument("--out-times", default=None, help="KITTI --out: also write its times here")
    p.add_argument("--report", default=None, help="JSON report to write (status, anchors, ...)")
    p.add_argument("--plot", default=None, help="plan view to write (.png, .svg, .pdf)")
    p.add_argument("--truth", default=None, help="true W trajectory: the report gets the ATE")
    p.add_argument(
        "--truth-format", choices=("tum", "kitti", "csv"), default=None,
        help="format of --truth (default: from its extension)",
    )  # fmt: skip
    p.add_argument("--truth-times", default=None, help="times file of a KITTI --truth")
    p.add_argument(
        "--sigma-range", type=float, default=None,
        help="absolute range noise, m, of rows without sigma_m (default: 0.5 without "
        "--sigma-fraction, else 0)",
    )  # fmt: skip
    p.add_argument(
        "--sigma-fraction", type=float, default=0.0, help="range noise proportional to range"
    )
    p.add_argument(
        "--vo-fraction",
        type=float,
        default=0.01,
        help="VO noise level: translation sigma per metre (heading: 0.1 rad/m per unit)",
    )
    p.add_argument(
        "--bias", choices=("shared", "per_station", "none"), default="shared",
        help="range bias: one for the radio, one per station, or none",
    )  # fmt: skip
    p.add_argument("--no-robust", action="store_true", help="no Huber kernel on the ranges")
    p.add_argument(
        "--no-covariances", action="store_true", help="skip covariances and protection levels"
    )
    p.add_argument("--no-calibrate", action="store_true", help="do not estimate the noise levels")
    p.add_argument("--quiet", action="store_true", help="no summary line or status line")
    p.set_defaults(func=_cmd_solve)


def _add_service_commands(sub: Any) -> None:
    """``serve`` and ``worker``: the service's processes."""
    fmt = _HelpFormatter
    p = sub.add_parser("serve", help="run the REST service (uvicorn)", formatter_class=fmt)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=8000, help="TCP port")
    p.add_argument(
        "--log-level", default="info", choices=LOG_LEVELS,
        help="uvicorn log level; info and more verbose also log each request",
    )  # fmt: skip
    p.add_argument("--workers", type=int, default=1, help="HTTP worker processes")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser(
        "worker", help="run estimation workers only (shared database)", formatter_class=fmt
    )
    p.add_argument("--threads", type=int, default=1, help="estimation threads per process")
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        help="worker processes here; they share the sessions with every live worker on the "
        "database (on this machine or others), which join and leave at any time",
    )
    p.add_argument(
        "--shard",
        type=_shard,
        default=None,
        help="i/n: a fixed shard i of n instead (and the sessions of shards without a worker)",
    )
    p.add_argument(
        "--log-level",
        default="warning",
        choices=LOG_LEVELS[:-1],
        help="debug also logs each solve (session, worker, start and end times)",
    )
    p.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        help="serve this process's Prometheus metrics on 127.0.0.1:PORT/metrics (one process)",
    )
    p.set_defaults(func=_cmd_worker)


def _add_maintenance_commands(sub: Any) -> None:
    """``openapi``, ``migrate``, ``rebuild`` and ``demo``."""
    fmt = _HelpFormatter
    p = sub.add_parser(
        "openapi", help="write (or --check) openapi/openapi.json", formatter_class=fmt
    )
    p.add_argument("--output", default=str(OPENAPI_PATH), help="where the document goes")
    p.add_argument(
        "--check", action="store_true", help="only check the file is up to date (exit 1 if not)"
    )
    p.set_defaults(func=_cmd_openapi)

    p = sub.add_parser(
        "migrate",
        help="bring the database schema to the newest migration (creates the database)",
        formatter_class=fmt,
    )
    p.set_defaults(func=_cmd_migrate)

    p = sub.add_parser(
        "rebuild",
        help="re-estimate a session from its log and compare (an existing database only)",
        formatter_class=fmt,
    )
    p.add_argument("session_id", help="the session's id, as the API gives it")
    p.add_argument("--tenant", default="default", help="the tenant owning it")
    p.set_defaults(func=_cmd_rebuild)

    p = sub.add_parser(
        "demo", help="serve on SQLite and replay a simulated two-station drive", formatter_class=fmt
    )
    p.add_argument("--seed", type=int, default=7, help="seed of the simulated drive")
    p.add_argument("--data-dir", default=None, help="SQLite directory (default: a temp dir)")
    p.set_defaults(func=_cmd_demo)


def main(argv: list[str] | None = None) -> int:
    """Run ``singlelink``; returns the exit status (2 with one line on stderr for expected
    errors: bad files or arguments, database errors)."""
    from sqlalchemy.exc import SQLAlchemyError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (CommandError, OSError, ValueError, SQLAlchemyError) as exc:
        print(f"singlelink {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        if os.environ.get("SINGLELINK_TRACEBACK"):
            raise
        return 2


if __name__ == "__main__":
    sys.exit(main())
