"""Engines and sessions. The embedded default is a SQLite file in the data directory.

Resolution order of the database URL: explicit argument (``--db``), ``GNMAP_DB_URL``, then
``sqlite:///<data dir>/gnmap.sqlite`` with the data dir from ``GNMAP_DATA_DIR`` (default
``./data``). The first two take a URL or the path of a SQLite file.

The password never travels with the URL into a flow run: Prefect stores a run's parameters and
shows them in its API and UI. Flows get :func:`url_without_password`; the password is in
:data:`PASSWORD_VARIABLE` in the environment of every process that connects (the command's
own, its local Dask workers, and, set by the operator, remote workers), and
:func:`make_engine` puts it back.
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker


def data_dir() -> Path:
    """The service's data directory (database file, caches, exports)."""
    return Path(os.environ.get("GNMAP_DATA_DIR", "data")).resolve()


def database_url(explicit: str | None = None) -> str:
    """The database URL to use (see module docstring). A value without ``://`` is the path of a
    SQLite file (``--db out/demo/gnmap.sqlite``)."""
    if url := explicit or os.environ.get("GNMAP_DB_URL"):
        return url if "://" in url else f"sqlite:///{Path(url).resolve()}"
    path = data_dir() / "gnmap.sqlite"
    path.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{path}"


def sqlite_file(url: str) -> Path | None:
    """The file of a SQLite URL (``None`` for another backend or an in-memory database)."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        return None
    return Path(parsed.database)


#: The environment variable that holds the database password for URLs given without one.
PASSWORD_VARIABLE = "GNMAP_DB_PASSWORD"
#: The database that password belongs to (a URL without password); default ``GNMAP_DB_URL``.
PASSWORD_TARGET_VARIABLE = "GNMAP_DB_PASSWORD_FOR"


def url_without_password(url: str) -> str:
    """The URL as flows receive it: without its password. The password, if there was one, is put
    in :data:`PASSWORD_VARIABLE` in this process's environment, which the processes it starts
    (local Dask workers) inherit, with the database it belongs to in :data:`PASSWORD_TARGET_VARIABLE`."""
    parsed = make_url(url)
    if parsed.password is None:
        return url
    # URL.set(password=None) keeps the password (None means "unchanged"); URL is a NamedTuple.
    public = parsed._replace(password=None).render_as_string(hide_password=False)
    os.environ[PASSWORD_VARIABLE] = str(parsed.password)
    os.environ[PASSWORD_TARGET_VARIABLE] = public
    return public


def _same_database(a: str, b: str) -> bool:
    ua, ub = make_url(a), make_url(b)
    return (ua.get_backend_name(), ua.username, ua.host, ua.port, ua.database) == (
        ub.get_backend_name(),
        ub.username,
        ub.host,
        ub.port,
        ub.database,
    )


def _with_password(url: str) -> str:
    """The URL with the password from :data:`PASSWORD_VARIABLE` when it has none of its own and
    names the database the password belongs to: a run started through the Prefect API with
    another host in its ``db_url`` must not get the password sent there."""
    password = os.environ.get(PASSWORD_VARIABLE)
    target = os.environ.get(PASSWORD_TARGET_VARIABLE) or os.environ.get("GNMAP_DB_URL")
    parsed = make_url(url)
    if not password or not target or parsed.password is not None or parsed.get_backend_name() == "sqlite":
        return url
    if not _same_database(url, target):
        return url
    return parsed.set(password=password).render_as_string(hide_password=False)


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


def _register_numpy_adapters() -> None:
    """Let psycopg2 send numpy scalars as the Python numbers they are. Values are converted where
    they enter ``db/`` (and the tests fail any query that still gets one); this is the second
    line: psycopg2 renders a float it does not know by its repr, so one ``np.float64`` that slips
    through makes PostgreSQL look for a schema "np" and fails a nightly run after it published.
    psycopg2 looks adapters up by exact type, so every scalar type the pipeline produces is named."""
    import numpy as np
    from psycopg2.extensions import adapt, register_adapter

    for kind in (np.float16, np.float32, np.float64):
        register_adapter(kind, lambda v: adapt(float(v)))
    for kind in (np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64):
        register_adapter(kind, lambda v: adapt(int(v)))
    register_adapter(np.bool_, lambda v: adapt(bool(v)))


def make_engine(url: str | None = None, *, read_only: bool = False) -> Engine:
    """An engine for the URL; SQLite gets foreign keys, WAL and a busy timeout.

    ``read_only`` (the commands that only read): SQLite opens the file with ``mode=ro``, so a
    database file the user may only read works and nothing can be written; PostgreSQL sessions
    are read-only transactions.

    Raises:
        ValueError: ``read_only`` and the SQLite file does not exist.
    """
    url = _with_password(database_url(url))
    if url.startswith("sqlite"):
        if read_only:
            path = make_url(url).database
            if not path or not Path(path).is_file():
                raise ValueError(f"no database at {path or url}: ingest tours first (gnmap ingest)")
            # A URI, quoted: a '#' or '?' in the path would otherwise end it (and SQLite would
            # open, read-write, the file named by the part before).
            uri = f"file:{quote(str(Path(path).resolve()))}?mode=ro"
            if not os.access(Path(path).resolve().parent, os.W_OK):
                # a WAL database needs its -shm file beside it even to read; in a directory we
                # may not write, nobody can be writing it in WAL mode either: read it as immutable
                uri += "&immutable=1"
            # check_same_thread off: the pool hands a connection to one thread at a time, but not always
            # the one that opened it (the review page's server reads in its request threads)
            engine = create_engine(
                "sqlite://", creator=lambda: sqlite3.connect(uri, uri=True, timeout=30, check_same_thread=False)
            )
            event.listen(engine, "connect", _sqlite_read_pragmas)
            return engine
        engine = create_engine(url, connect_args={"timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    if make_url(url).get_driver_name() == "psycopg2":
        _register_numpy_adapters()  # idempotent (a dict entry per type); psycopg 3 has its own numpy dumpers
    if read_only:
        return create_engine(url, pool_pre_ping=True, connect_args={"options": "-c default_transaction_read_only=on"})
    return create_engine(url, pool_pre_ping=True)


def _sqlite_read_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA busy_timeout=30000")  # no journal_mode: changing it would write
    cur.close()


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


# ------------------------------------------------------------- scratch PostgreSQL databases
# For the tests and the benchmarks: a fresh database per run on a server reached through an
# administrative URL (e.g. ``postgresql+psycopg2://postgres@127.0.0.1:5432/postgres``).


def server_reachable(url: str, timeout_s: int = 3) -> bool:
    """True when a database server answers ``select 1`` at ``url``."""
    from sqlalchemy import text

    try:
        engine = create_engine(url, connect_args={"connect_timeout": timeout_s})
        with engine.connect() as conn:
            conn.execute(text("select 1"))
        engine.dispose()
        return True
    except Exception:
        return False


def create_scratch_database(admin_url: str, prefix: str) -> str:
    """Create an empty database named ``{prefix}_<random>`` and return its URL."""
    import uuid

    from sqlalchemy import text

    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return admin_url.rsplit("/", 1)[0] + "/" + name


def drop_scratch_database(admin_url: str, url: str) -> None:
    """Drop a database made by :func:`create_scratch_database` (its open connections first)."""
    from sqlalchemy import text

    name = url.rsplit("/", 1)[1]
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'"))
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
    admin.dispose()
