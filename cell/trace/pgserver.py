"""A throwaway PostgreSQL server in a temporary directory, for the tests and ``cell bench trace``.

Uses the Debian ``postgresql`` package's ``initdb`` and ``pg_ctl`` (installed by scripts/install-system-deps.sh).
PostgreSQL refuses to run as root: then the server runs as the ``postgres`` system user through ``runuser``.
It listens on 127.0.0.1 only, on a free port, trusts local connections (user ``cell``, no password) and is
removed by :meth:`ThrowawayPostgres.stop`.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path


class PostgresUnavailable(RuntimeError):
    """No PostgreSQL server binaries here (or no unprivileged user to run them as)."""


def _bindir() -> Path:
    found = shutil.which("pg_ctl")
    if found and Path(found).resolve().parent.joinpath("initdb").exists():
        return Path(found).resolve().parent
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"), key=lambda p: int(p.split("/")[4]))
    if not candidates:
        raise PostgresUnavailable(
            "no PostgreSQL server binaries (initdb, pg_ctl): install Debian's postgresql package "
            "(sh scripts/install-system-deps.sh)"
        )
    return Path(candidates[-1]).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ThrowawayPostgres:
    def __init__(self, *, durable: bool = False, root: Path | None = None, port: int | None = None) -> None:
        """A new server in a new temporary directory; with ``root`` and ``port``: the server already there."""
        self.bindir = _bindir()
        self.durable = durable
        self.root = Path(tempfile.mkdtemp(prefix="cell-pg-")) if root is None else root
        self.data = self.root / "data"
        self.port = _free_port() if port is None else port
        self._as: list[str] = []
        if os.geteuid() == 0:
            if shutil.which("runuser") is None:
                raise PostgresUnavailable("running as root and runuser is missing: cannot start PostgreSQL")
            try:
                import pwd

                pw = pwd.getpwnam("postgres")
            except KeyError:
                raise PostgresUnavailable(
                    "running as root and there is no postgres user to run the server"
                ) from None
            os.chown(self.root, pw.pw_uid, pw.pw_gid)
            self._as = ["runuser", "-u", "postgres", "--"]

    def _run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*self._as, *args], capture_output=True, text=True, check=check, timeout=120, cwd=self.root
        )

    def start(self) -> ThrowawayPostgres:
        if not self.data.exists():
            self._run(
                str(self.bindir / "initdb"), "-D", str(self.data), "-U", "cell", "--auth=trust", "-E", "UTF8",
                "--no-sync", "--locale=C.UTF-8",
            )  # fmt: skip
        opts = f"-k {self.root} -p {self.port} -c listen_addresses=127.0.0.1 -c max_connections=100"
        if not self.durable:  # a test server: a crash of the machine may lose it, nobody minds
            opts += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
        proc = self._run(
            str(self.bindir / "pg_ctl"), "-D", str(self.data), "-o", opts, "-l", str(self.root / "log"), "-w",
            "-t", "60", "start", check=False,
        )  # fmt: skip
        if proc.returncode != 0:
            log = (
                (self.root / "log").read_text(errors="replace")[-2000:]
                if (self.root / "log").exists()
                else ""
            )
            raise PostgresUnavailable(f"pg_ctl start failed: {proc.stderr.strip()} {log}")
        return self

    def stop(self, *, remove: bool = False) -> None:
        """Stop the server (fast shutdown: sessions are ended, committed data is kept)."""
        self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop", check=False)
        if remove:
            shutil.rmtree(self.root, ignore_errors=True)

    @property
    def spec(self) -> str:
        """``<root>:<port>``, what :meth:`attach` takes in another process."""
        return f"{self.root}:{self.port}"

    @classmethod
    def attach(cls, spec: str) -> ThrowawayPostgres:
        """The running server another process started (its :attr:`spec`), to use, stop and start again."""
        root, _, port = spec.rpartition(":")
        return cls(root=Path(root), port=int(port))

    def url(self, dbname: str = "postgres") -> str:
        return f"postgresql://cell@127.0.0.1:{self.port}/{dbname}"

    def create_database(self, name: str) -> str:
        import psycopg

        with psycopg.connect(
            f"host=127.0.0.1 port={self.port} user=cell dbname=postgres", autocommit=True
        ) as c:
            c.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def __enter__(self) -> ThrowawayPostgres:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop(remove=True)
