"""Database URLs: the password stays out of what flows receive and comes back at connection."""

from __future__ import annotations

import os

import pytest

from db.session import PASSWORD_VARIABLE, make_engine, url_without_password


def test_the_password_moves_to_the_environment_and_back(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PASSWORD_VARIABLE, raising=False)
    public = url_without_password("postgresql+psycopg2://gnmap:p%40ss@db.example:5432/gnmap")
    assert public == "postgresql+psycopg2://gnmap@db.example:5432/gnmap"
    assert os.environ[PASSWORD_VARIABLE] == "p@ss"  # decoded
    engine = make_engine(public)
    assert engine.url.password == "p@ss" and engine.url.username == "gnmap"
    # a URL with a password of its own keeps it
    assert make_engine("postgresql+psycopg2://u:other@db.example/x").url.password == "other"


def test_urls_without_password_and_sqlite_are_left_alone(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(PASSWORD_VARIABLE, "pw")
    assert url_without_password("postgresql+psycopg2://u@h/x") == "postgresql+psycopg2://u@h/x"
    sqlite = f"sqlite:///{tmp_path / 'a.sqlite'}"
    assert make_engine(sqlite).url.password is None
