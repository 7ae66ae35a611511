"""What every command shares (cli/common.py): one-line errors and usage errors, run in-process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli import EXIT_REJECTED, main

# The commands' flows report to the session's Prefect server (a command starts its own only when
# none is configured: tests/runtime/test_prefect_server.py).
pytestmark = pytest.mark.usefixtures("prefect_api")


@pytest.mark.parametrize(
    ("error", "status"),
    [(RuntimeError("boom"), 1), (PermissionError(13, "Permission denied"), 1), (ValueError("bad"), 2)],
)
def test_errors_are_one_line_not_a_traceback(
    error: Exception, status: int, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import cli.releases

    def fail(args):  # type: ignore[no-untyped-def]
        raise error

    monkeypatch.setattr(cli.releases, "_cmd_releases", fail)
    assert main(["releases"]) == status
    err = capsys.readouterr().err
    assert err.startswith("gnmap: error: ") and "Traceback" not in err and len(err.splitlines()) == 1
    monkeypatch.setenv("GNMAP_DEBUG", "1")
    with pytest.raises(type(error)):
        main(["releases"])


@pytest.mark.parametrize(
    "argv",
    [
        ["diff", "1", "99999999999999999999"],
        ["export", "--release", "99999999999999999999", "--out", "x.geojson"],
        ["rejections", "--last", "99999999999999999999"],
        ["view", "--port", "99999"],
        ["view", "--port", "-1"],
        ["changes", "confirm", "0"],
    ],
)
def test_out_of_range_numbers_are_usage_errors_not_tracebacks(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    # each was a traceback from the database driver or the socket (#28 item 18)
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and ("must be 1 to" in err or "a port is 0 to 65535" in err)


def test_a_file_name_that_is_not_utf8_costs_only_itself(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # such a name in a batch lost the whole batch: no flow run, no tour, no rejection (#28 item 1)
    import os

    from db import queries as q
    from db.session import make_engine, session_factory
    from tests.pipeline.ingest.tour_samples import make_tour

    good = tmp_path / "ok.jsonl"
    good.write_text(json.dumps(make_tour("t-good")) + "\n")
    bad = Path(os.fsdecode(bytes(tmp_path) + b"/bad_\xff.jsonl"))
    bad.write_bytes((json.dumps(make_tour("t-bad")) + "\n").encode())
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert main(["ingest", str(good), str(bad), "--db", url]) == EXIT_REJECTED
    assert "not UTF-8" in capsys.readouterr().err
    with session_factory(make_engine(url))() as s:
        assert q.find_tour(s, "t-good") is not None and q.find_tour(s, "t-bad") is None
        (rejection,) = q.rejections(s)
        assert "not UTF-8" in rejection.reason and "\\udcff" in rejection.source_file
