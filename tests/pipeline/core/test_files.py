"""Atomic writes (pipeline/core/files.py): the target is the old file or the whole new one, and no
temporary file is left behind either way."""

from __future__ import annotations

import os
import sqlite3
import stat
from contextlib import closing
from pathlib import Path

import pytest

from pipeline.core.files import atomic_write


def test_success_replaces_the_file_and_leaves_nothing_else(tmp_path: Path) -> None:
    target = tmp_path / "map.geojson"
    target.write_text("old")
    with atomic_write(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".map.geojson.") and tmp.suffix == ".tmp"
        assert not tmp.exists()  # the writer creates it
        tmp.write_text("new")
        assert target.read_text() == "old"  # not visible before the block ends
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.geojson"]


def test_a_new_file_gets_the_usual_permissions(tmp_path: Path) -> None:
    with atomic_write(tmp_path / "a.json") as tmp:
        tmp.write_text("{}")
    plain = tmp_path / "b.json"
    plain.write_text("{}")
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)


@pytest.mark.parametrize("existed", [True, False])
def test_failure_leaves_the_old_file_and_no_partial_or_temporary_file(tmp_path: Path, existed: bool) -> None:
    target = tmp_path / "tours.jsonl"
    if existed:
        target.write_text("old\n")
    with pytest.raises(RuntimeError, match="mid-write"), atomic_write(target) as tmp:
        with open(tmp, "w") as out:
            out.write("partial")
        raise RuntimeError("mid-write")
    assert target.read_text() == "old\n" if existed else not target.exists()
    assert [p.name for p in tmp_path.iterdir()] == (["tours.jsonl"] if existed else [])


def test_failure_removes_the_writers_side_files(tmp_path: Path) -> None:
    """A failed SQLite writer: neither the database nor a journal beside it stays."""
    target = tmp_path / "release.gpkg"
    with pytest.raises(RuntimeError, match="mid-transaction"), atomic_write(target) as tmp:
        with closing(sqlite3.connect(tmp)) as db:
            db.execute("CREATE TABLE t (x INTEGER)")
            db.commit()
        Path(f"{tmp}-journal").write_bytes(b"rollback journal")  # what an interrupted transaction leaves
        raise RuntimeError("mid-transaction")
    assert list(tmp_path.iterdir()) == []


def test_a_block_that_writes_nothing_fails_and_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "card.json"
    target.write_text("old")
    with pytest.raises(FileNotFoundError), atomic_write(target):
        pass
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["card.json"]


def test_the_glob_of_side_files_is_literal(tmp_path: Path) -> None:
    """A target name with glob characters removes only its own temporary files."""
    other = tmp_path / "x.tmp-journal"
    other.write_text("not ours")
    with atomic_write(tmp_path / "[x]*.json") as tmp:
        tmp.write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["[x]*.json", "x.tmp-journal"]


def test_anything_but_a_regular_file_is_never_replaced(tmp_path: Path) -> None:
    # `gnmap export --out /dev/full` (as root) replaced the device node (#28 item 3)
    fifo, folder, link = tmp_path / "fifo", tmp_path / "dir", tmp_path / "link"
    os.mkfifo(fifo)
    folder.mkdir()
    (tmp_path / "real").write_text("x")
    link.symlink_to(tmp_path / "real")
    for target in (fifo, folder, link, Path("/dev/null")):
        with pytest.raises(FileExistsError, match="not a regular file"), atomic_write(target) as tmp:
            tmp.write_text("new")
    assert (tmp_path / "real").read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == [
        "dir",
        "fifo",
        "link",
        "real",
    ]
