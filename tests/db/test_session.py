"""Database URLs: the password stays out of what flows receive and comes back at connection."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from db.session import PASSWORD_TARGET_VARIABLE, PASSWORD_VARIABLE, make_engine, url_without_password


def test_the_password_moves_to_the_environment_and_back(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PASSWORD_VARIABLE, raising=False)
    monkeypatch.delenv(PASSWORD_TARGET_VARIABLE, raising=False)
    public = url_without_password("postgresql+psycopg2://gnmap:p%40ss@db.example:5432/gnmap")
    assert public == "postgresql+psycopg2://gnmap@db.example:5432/gnmap"
    assert os.environ[PASSWORD_VARIABLE] == "p@ss"  # decoded
    engine = make_engine(public)
    assert engine.url.password == "p@ss" and engine.url.username == "gnmap"
    # a URL with a password of its own keeps it
    assert make_engine("postgresql+psycopg2://u:other@db.example/x").url.password == "other"


def test_the_password_goes_to_its_own_database_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """A run started through the Prefect API may name another host in its db_url: the password
    must not be sent there."""
    monkeypatch.delenv("GNMAP_DB_URL", raising=False)
    url_without_password("postgresql+psycopg2://gnmap:pw@db.example:5432/gnmap")
    assert make_engine("postgresql+psycopg2://gnmap@db.example:5432/gnmap").url.password == "pw"
    for elsewhere in ("attacker.example:5432/gnmap", "db.example:5433/gnmap", "db.example:5432/other"):
        assert make_engine(f"postgresql+psycopg2://gnmap@{elsewhere}").url.password is None
    monkeypatch.delenv(PASSWORD_TARGET_VARIABLE)
    assert make_engine("postgresql+psycopg2://gnmap@db.example:5432/gnmap").url.password is None
    monkeypatch.setenv("GNMAP_DB_URL", "postgresql+psycopg2://gnmap@db.example:5432/gnmap")  # compose's way
    assert make_engine("postgresql+psycopg2://gnmap@db.example:5432/gnmap").url.password == "pw"


def test_urls_without_password_and_sqlite_are_left_alone(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(PASSWORD_VARIABLE, "pw")
    assert url_without_password("postgresql+psycopg2://u@h/x") == "postgresql+psycopg2://u@h/x"
    sqlite = f"sqlite:///{tmp_path / 'a.sqlite'}"
    assert make_engine(sqlite).url.password is None


def test_a_read_only_sqlite_path_may_hold_uri_characters(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from sqlalchemy import text

    folder = tmp_path / "a#b c%"  # (a "?" ends any SQLAlchemy URL's path, read-write ones too)
    folder.mkdir()
    path = folder / "g.sqlite"
    with make_engine(f"sqlite:///{path}").begin() as conn:
        conn.execute(text("create table t (x integer)"))
        conn.execute(text("insert into t values (7)"))
    with make_engine(f"sqlite:///{path}", read_only=True).connect() as conn:
        assert conn.execute(text("select x from t")).scalar() == 7
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a#b c%"]  # no stray file at 'a'


def test_postgresql_takes_numpy_scalars_as_numbers(pg_url: str) -> None:
    """The second line behind converting at the boundary: psycopg2 would write ``np.float64(1.5)``
    into the SQL (``schema "np" does not exist``). The suite's guard still fails any query that
    gets a numpy scalar, so it is switched off around this one."""
    import numpy as np
    from sqlalchemy import event, text
    from sqlalchemy.engine import Engine

    from tests.conftest import no_numpy_check

    engine = make_engine(pg_url)
    event.remove(Engine, "before_cursor_execute", no_numpy_check)
    try:
        with engine.connect() as conn:
            row = conn.execute(
                text("select cast(:f as double precision), cast(:g as real), cast(:i as bigint), cast(:b as boolean)"),
                {"f": np.float64(1.5), "g": np.float32(0.25), "i": np.int64(2**40), "b": np.bool_(True)},
            ).one()
    finally:
        event.listen(Engine, "before_cursor_execute", no_numpy_check)
        engine.dispose()
    assert tuple(row) == (1.5, 0.25, 2**40, True)
    assert all(type(v) in (float, int, bool) for v in row)


def test_a_wal_database_in_a_directory_we_may_not_write_is_read_as_immutable(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    # `releases`, `regions`, `export` failed there: WAL needs its -shm file even to read (#28 item
    # 17). Root may write anywhere, so the directory's permission is what os.access answers here.
    import sqlite3

    from sqlalchemy import text

    import db.session

    path = tmp_path / "g.sqlite"
    engine = make_engine(f"sqlite:///{path}")
    with engine.begin() as conn:
        conn.execute(text("create table t (x integer)"))
        conn.execute(text("insert into t values (7)"))
    engine.dispose()
    opened: list[str] = []
    real_connect = sqlite3.connect

    def connect(database: str, **kwargs):  # type: ignore[no-untyped-def]
        opened.append(database)
        return real_connect(database, **kwargs)

    monkeypatch.setattr(db.session.sqlite3, "connect", connect)
    monkeypatch.setattr(db.session.os, "access", lambda p, mode: str(p) != str(tmp_path.resolve()))
    with make_engine(f"sqlite:///{path}", read_only=True).connect() as conn:
        assert conn.execute(text("select x from t")).scalar() == 7
    assert opened and opened[0].endswith("?mode=ro&immutable=1")
    monkeypatch.setattr(db.session.os, "access", lambda p, mode: True)
    opened.clear()
    with make_engine(f"sqlite:///{path}", read_only=True).connect() as conn:
        assert conn.execute(text("select x from t")).scalar() == 7
    assert opened[0].endswith("?mode=ro")


def test_a_database_given_as_a_path_is_that_sqlite_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from db.session import database_url, sqlite_file

    monkeypatch.chdir(tmp_path)
    assert database_url("out/demo/gnmap.sqlite") == f"sqlite:///{tmp_path / 'out/demo/gnmap.sqlite'}"
    monkeypatch.setenv("GNMAP_DB_URL", "x.sqlite")
    assert database_url() == f"sqlite:///{tmp_path / 'x.sqlite'}"
    assert database_url("postgresql+psycopg2://u@h/db") == "postgresql+psycopg2://u@h/db"
    assert sqlite_file(database_url("a.sqlite")) == tmp_path / "a.sqlite"
    assert sqlite_file("sqlite://") is None and sqlite_file("postgresql+psycopg2://u@h/db") is None
