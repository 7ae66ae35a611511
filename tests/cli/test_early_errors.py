"""What is wrong before any work is one line and exit 2, before a Prefect server starts (issue 26):
missing or unreadable inputs, an absent or empty database, an unknown region."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

import cli.service
from cli import main


@pytest.fixture(autouse=True)
def no_server(monkeypatch: pytest.MonkeyPatch) -> None:
    """A command that reaches its flow server fails the test."""

    @contextmanager
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("a Prefect server was asked for")
        yield

    monkeypatch.setattr(cli.service, "flow_server", refuse)


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


def test_ingest_of_a_missing_file_or_a_directory_says_so_and_ingests_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.pipeline.ingest.tour_samples import make_tour

    good = tmp_path / "good.jsonl"
    good.write_text(json.dumps(make_tour("t1")) + "\n")
    db = tmp_path / "db.sqlite"
    assert main(["ingest", str(good), str(tmp_path / "nope.json"), str(tmp_path), "--db", str(db)]) == 2
    err = _error_line(capsys)
    assert f"{tmp_path / 'nope.json'}: no such file" in err and f"{tmp_path}: is a directory" in err
    assert not db.exists()  # nothing ingested, no database created


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_ingest_of_an_unreadable_file_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    locked = tmp_path / "locked.jsonl"
    locked.write_text("{}\n")
    locked.chmod(0)
    assert main(["ingest", str(locked), "--db", str(tmp_path / "db.sqlite")]) == 2
    assert f"{locked}: not readable" in _error_line(capsys)


@pytest.mark.parametrize("command", ["rebuild", "refuse"])
def test_a_release_from_an_absent_database_is_refused_and_creates_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    db = tmp_path / "absent.sqlite"
    assert main([command, "--db", f"sqlite:///{db}"]) == 2
    assert f"no database at {db}" in _error_line(capsys)
    assert not db.exists()


def test_a_release_from_a_database_without_tours_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp_path / "empty.sqlite"
    assert main(["db", "upgrade", "--db", str(db)]) == 0
    capsys.readouterr()
    assert main(["rebuild", "--db", str(db)]) == 2
    assert "holds no tours" in _error_line(capsys)


def test_db_takes_a_path_as_well_as_a_url(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The README's `gnmap view --db out/demo/gnmap.sqlite` failed: "Could not parse SQLAlchemy URL"."""
    db = tmp_path / "sub dir" / "a.sqlite"
    db.parent.mkdir()
    assert main(["db", "upgrade", "--db", str(db)]) == 0
    assert db.is_file()
    assert main(["releases", "--db", str(db)]) == 0
    assert main(["releases", "--db", f"sqlite:///{db}"]) == 0
