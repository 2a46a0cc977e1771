"""A throwaway PostgreSQL cluster: ``initdb`` in a temporary directory, ``pg_ctl start`` on a
free loopback port (as ``postgres`` or ``nobody`` when run as root, which PostgreSQL refuses).
Used by the test fixtures and by ``bench.reliability`` (which kills and restarts it)."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from singlelink.app.server import free_port


def pg_bin(name: str) -> str | None:
    """A PostgreSQL server binary on PATH or in the distribution's versioned directory."""
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return candidates[-1] if candidates else None


def _unprivileged_user() -> str | None:
    if os.geteuid() != 0:
        return None
    for user in ("postgres", "nobody"):
        try:
            pwd.getpwnam(user)
            return user
        except KeyError:
            continue
    raise RuntimeError("running as root and no unprivileged user to run PostgreSQL as")


class PgCluster:
    """``initdb`` at construction (raises ``RuntimeError`` when the binaries are missing or it
    fails); :meth:`start`, :meth:`kill` (SIGKILL of the postmaster), :meth:`stop`,
    :meth:`remove`; ``url`` is ``postgresql://postgres@127.0.0.1:PORT``."""

    def __init__(self) -> None:
        self.initdb, self.pg_ctl = pg_bin("initdb"), pg_bin("pg_ctl")
        if self.initdb is None or self.pg_ctl is None:
            raise RuntimeError("PostgreSQL server binaries (initdb, pg_ctl) not found")
        user = _unprivileged_user()
        self.root = Path(tempfile.mkdtemp(prefix="singlelink-pg-"))
        self.data, self.sock = self.root / "data", self.root / "sock"
        self.sock.mkdir()
        if user is not None:
            pw = pwd.getpwnam(user)
            for p in (self.root, self.sock):
                os.chown(p, pw.pw_uid, pw.pw_gid)
        self.prefix = ["runuser", "-u", user, "--"] if user is not None else []
        self.port = free_port()
        self.url = f"postgresql://postgres@127.0.0.1:{self.port}"
        args = ("-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
        try:
            self._run(self.initdb, *args)
        except RuntimeError:
            shutil.rmtree(self.root, ignore_errors=True)
            raise

    def _run(self, *cmd: str) -> None:
        try:
            subprocess.run([*self.prefix, *cmd], check=True, capture_output=True, cwd=self.root)
        except subprocess.CalledProcessError as exc:
            detail = (exc.stderr or b"").decode(errors="replace")[-2000:]
            raise RuntimeError(f"{Path(cmd[0]).name} failed: {detail}") from exc

    def start(self, extra: str = "") -> None:
        """Start the server (``extra``: more ``-c name=value`` options)."""
        opts = f"-p {self.port} -k {self.sock} -c listen_addresses=127.0.0.1 -c fsync=off"
        opts += f" {extra}" if extra else ""
        log = self.root / "server.log"
        self._run(
            self.pg_ctl, "-D", str(self.data), "-o", opts, "-l", str(log), "-w", "-t", "60", "start"
        )

    def kill(self) -> None:
        """SIGKILL the postmaster (its backends then exit): a crash, not a shutdown."""
        pid = int((self.data / "postmaster.pid").read_text().split()[0])
        subprocess.run([*self.prefix, "kill", "-9", str(pid)], check=True)

    def stop(self) -> None:
        subprocess.run(
            [*self.prefix, self.pg_ctl, "-D", str(self.data), "-m", "immediate", "stop"],
            cwd=self.root,
            capture_output=True,
        )

    def remove(self) -> None:
        self.stop()
        shutil.rmtree(self.root, ignore_errors=True)
