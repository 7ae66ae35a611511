"""Map freshness through the commands and flows: a rebuild whose tours show a removed crossing
lists it, emits ``gnmap.map.changed`` and puts it in the diff and the export; a region whose
change test is off lists nothing. On both backends: PostgreSQL is the production one, and its
driver renders a numpy scalar that reaches a query as ``np.float64(...)`` (a schema "np")."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import flows.service
from cli import main
from db import queries as q
from db.session import make_engine, session_factory
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from tests.conftest import RemovedCrossing

pytestmark = pytest.mark.usefixtures("prefect_api")


def test_a_rebuild_lists_the_change_emits_the_event_and_the_diff_names_it(
    db_url: str,
    tmp_path: Path,
    removed_crossing: RemovedCrossing,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    url = db_url
    n = removed_crossing.n_before
    write_tours_jsonl(removed_crossing.tours[:n], tmp_path / "before.jsonl")
    write_tours_jsonl(removed_crossing.tours[n:], tmp_path / "after.jsonl")
    events: list[tuple[str, dict, dict]] = []
    monkeypatch.setattr(flows.service, "emit_event", lambda e, resource, payload: events.append((e, resource, payload)))
    monkeypatch.setenv("GNMAP_DATA_DIR", str(tmp_path))  # previews go to its previews/
    rebuild = ["rebuild", "--method", "vote", "--db", url]  # aligned, as the nightly rebuild

    assert main(["ingest", str(tmp_path / "before.jsonl"), "--db", url]) == 0
    assert main(rebuild) == 0
    assert not [e for e in events if e[0] == flows.service.MAP_CHANGED_EVENT]
    assert main(["ingest", str(tmp_path / "after.jsonl"), "--db", url]) == 0
    assert main(rebuild) == 0
    changed = [(r, p) for e, r, p in events if e == flows.service.MAP_CHANGED_EVENT]
    assert len(changed) == 1
    resource, payload = changed[0]
    with session_factory(make_engine(url))() as s:
        (region,) = q.list_regions(s)
        latest = q.latest_published_release(s, region.id)
        assert latest is not None
        rows = q.changes_of_release(s, latest.id)
    assert resource["prefect.resource.id"] == f"gnmap.region.{region.name}" and payload["release_id"] == latest.id
    assert payload["new_changes"].get("removed", 0) >= 1
    assert any(r.category == "ped_crossing" and r.kind == "removed" for r in rows)
    assert (tmp_path / "previews" / f"release-{latest.id}-changes.png").stat().st_size > 0

    capsys.readouterr()
    assert main(["diff", "--db", url]) == 0
    out = capsys.readouterr().out
    assert f"changes of the world ({len(rows)} detected by the newer release)" in out and "re-fusion noise:" in out
    assert main(["export", "--format", "geojson", "--out", str(tmp_path / "map.geojson"), "--db", url]) == 0
    layer = json.loads((tmp_path / "map.changes.geojson").read_text())
    assert len(layer["features"]) == len(rows)

    # the same region with the change test off: the next rebuild re-fuses and lists nothing
    assert main(["regions", "freshness", region.name, "--set", "detect=false", "--db", url]) == 0
    assert '"detect": false' in capsys.readouterr().out
    assert main(rebuild) == 0
    with session_factory(make_engine(url))() as s:
        newest = q.latest_published_release(s, region.id)
        assert newest is not None and newest.id != latest.id and q.changes_of_release(s, newest.id) == []
