"""A throwaway PostgreSQL server for tests: ``initdb`` in a fresh temporary directory, the server
listening on a Unix socket in that directory only (no TCP port, so parallel test runs never
collide), ``pg_ctl stop -m immediate`` and the directory removed at the end.

PostgreSQL refuses to run as root ("root" execution of the PostgreSQL server is not permitted).
Run as root (CI machines, containers), the server programs run as the ``postgres`` user, which
Debian's ``postgresql`` package creates, or else as ``nobody``, and the directory is given to that
user. The test process and the workers it starts connect as the database superuser ``drift``
(trust authentication: nothing but the socket in a private directory can reach it).
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from glob import glob
from pathlib import Path

PROGRAMS = ("initdb", "pg_ctl", "postgres")
DEBIAN_BIN_GLOB = "/usr/lib/postgresql/*/bin"  # Debian's postgresql-NN packages install here
SERVER_USERS = ("postgres", "nobody")  # who runs the server when the tests run as root
DB_USER = "drift"
DB_NAME = "drift_sweep"
PORT = 5432  # names the socket file (.s.PGSQL.5432) in the private directory; no TCP listener
START_TIMEOUT_S = 60
# set by .ci/run, where postgresql is installed: a missing server or driver fails the tests
# instead of skipping them
REQUIRE_ENV = "DRIFT_REQUIRE_POSTGRES"
# A fast, disposable server: nothing needs to survive a crash of the test machine
SERVER_CONF = """
listen_addresses = ''
unix_socket_directories = '{socket_dir}'
port = {port}
fsync = off
synchronous_commit = off
full_page_writes = off
"""


def _version(bin_dir: str) -> int:
    name = Path(bin_dir).parent.name
    return int(name) if name.isdigit() else 0


def find_bin_dir() -> Path | None:
    """The directory holding initdb, pg_ctl and postgres: PATH's ``initdb`` (symlinks followed),
    else the newest ``/usr/lib/postgresql/<version>/bin``; None when there is none."""
    candidates: list[Path] = []
    on_path = shutil.which("initdb")
    if on_path:
        candidates += [Path(on_path).parent, Path(on_path).resolve().parent]
    candidates += [Path(d) for d in sorted(glob(DEBIAN_BIN_GLOB), key=_version, reverse=True)]
    for directory in candidates:
        if all(os.access(directory / name, os.X_OK) for name in PROGRAMS):
            return directory
    return None


@dataclass(frozen=True)
class Server:
    root: Path  # the temporary directory: data/, server.log and the socket
    url: str  # SQLAlchemy URL of the database DB_NAME
    log: Path


def _server_user() -> pwd.struct_passwd | None:
    """Who runs the server programs: None (this user) unless we are root."""
    if os.geteuid() != 0:
        return None
    for name in SERVER_USERS:
        try:
            return pwd.getpwnam(name)
        except KeyError:
            continue
    raise RuntimeError(
        "running as root, and there is no postgres or nobody user to run the PostgreSQL server "
        "as (PostgreSQL refuses to run as root)"
    )


def _run(cmd: list[str], cwd: Path, user: pwd.struct_passwd | None) -> None:
    as_user = {}
    if user is not None:
        as_user = {"user": user.pw_uid, "group": user.pw_gid, "extra_groups": []}
    env = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, **as_user)
    if done.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} exited {done.returncode}: {(done.stdout + done.stderr).strip()}"
        )


@contextmanager
def postgres_server(bin_dir: Path) -> Iterator[Server]:
    """Start a server in a new temporary directory, create DB_NAME, yield it; stop and remove."""
    user = _server_user()
    # under /tmp, not pytest's tmp_path: a Unix socket's path has at most 107 bytes, and as root
    # pytest's folders (mode 0700, root's) are closed to the server's user
    root = Path(tempfile.mkdtemp(prefix="drift-pg-"))
    data, log = root / "data", root / "server.log"
    started = False
    try:
        if user is not None:
            os.chown(root, user.pw_uid, user.pw_gid)
        initdb = [str(bin_dir / "initdb"), "-D", str(data), "-U", DB_USER, "--auth=trust"]
        _run([*initdb, "--no-locale", "--encoding=UTF8", "--no-sync"], root, user)
        with open(data / "postgresql.conf", "a") as conf:  # appending keeps the file's owner
            conf.write(SERVER_CONF.format(socket_dir=root, port=PORT))
        pg_ctl = [str(bin_dir / "pg_ctl"), "-D", str(data)]
        try:
            _run([*pg_ctl, "-l", str(log), "-w", "-t", str(START_TIMEOUT_S), "start"], root, user)
        except RuntimeError as exc:
            tail = log.read_text()[-2000:] if log.exists() else "(no server log)"
            raise RuntimeError(f"{exc}\nserver log:\n{tail}") from None
        started = True
        import psycopg2

        connection = psycopg2.connect(host=str(root), port=PORT, user=DB_USER, dbname="postgres")
        try:
            connection.autocommit = True  # CREATE DATABASE cannot run in a transaction
            with connection.cursor() as cursor:
                cursor.execute(f"CREATE DATABASE {DB_NAME}")
        finally:
            connection.close()
        url = f"postgresql+psycopg2://{DB_USER}@/{DB_NAME}?host={root}&port={PORT}"
        yield Server(root=root, url=url, log=log)
    finally:
        if started:
            _run([*pg_ctl, "stop", "-m", "immediate", "-w"], root, user)
        shutil.rmtree(root, ignore_errors=True)
