"""The service commands (cli/service.py, regions.py, releases.py) on both backends, run in-process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli import EXIT_REJECTED, main

# The commands' flows report to the session's Prefect server (a command starts its own only when
# none is configured: tests/runtime/test_prefect_server.py).
pytestmark = pytest.mark.usefixtures("prefect_api")


def test_regions_and_region_scoped_rebuild_export_releases_and_diff(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two configured cities in one UTM zone through the command line: `regions add`, ingest (one
    event per region), `rebuild --region` limits the release to that city, export/releases/diff
    take --region, and a tour in no region is rejected once auto-creation is off."""
    from sqlalchemy import select

    import flows.service
    from db import queries as q
    from db.models import RejectedInput
    from db.session import make_engine, session_factory
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours

    url = f"sqlite:///{tmp_path / 'cities.sqlite'}"
    sim = SimulatorConfig(route_length_m=(150.0, 300.0))
    files = {}
    origins = {"karlsruhe": (11, (8.40, 49.01)), "stuttgart": (12, (9.18, 48.78)), "berlin": (13, (13.40, 52.52))}
    for name, (seed, origin) in origins.items():
        city = generate_city(CityConfig(seed=seed, size_m=(160.0, 160.0), origin_lonlat_deg=origin))
        files[name] = tmp_path / f"{name}.jsonl"
        write_tours_jsonl(simulate_tours(city, sim, 3, seed, vehicle_prefix=name[:2]), files[name])

    assert main(["regions", "add", "karlsruhe", "--bbox", "8.38", "49.00", "8.42", "49.02", "--db", url]) == 0
    assert main(["regions", "--db", url, "add", "stuttgart", "--bbox", "9.16", "48.77", "9.20", "48.79"]) == 0
    assert main(["regions", "add", "karlsruhe", "--bbox", "8.38", "49.00", "8.42", "49.02", "--db", url]) == 2
    assert main(["regions", "add", "bad", "--bbox", "8.42", "49.00", "8.38", "49.02", "--db", url]) == 2
    capsys.readouterr()
    assert main(["regions", "--db", url]) == 0
    listing = capsys.readouterr().out
    assert "| karlsruhe | configured | EPSG:32632 |" in listing and "| stuttgart | configured | EPSG:32632 |" in listing
    assert "auto-created regions: on" in listing

    events: list[tuple[str, dict, dict]] = []
    monkeypatch.setattr(flows.service, "emit_event", lambda e, resource, payload: events.append((e, resource, payload)))
    assert main(["ingest", str(files["karlsruhe"]), str(files["stuttgart"]), "--db", url]) == 0
    assert [(r["prefect.resource.id"], p["region"], p["tours"]) for _, r, p in events] == [
        ("gnmap.region.karlsruhe", "karlsruhe", 3),
        ("gnmap.region.stuttgart", "stuttgart", 3),
    ]
    assert all(e == flows.service.TOURS_INGESTED_EVENT and p["dirty_tiles"] > 0 for e, _, p in events)

    sessions = session_factory(make_engine(url))

    def releases_of(region: str) -> list[int]:
        with sessions() as s:
            return [r.id for r in q.list_releases(s, q.get_region(s, region).id)]  # type: ignore[union-attr]

    assert main(["rebuild", "--region", "nowhere", "--method", "vote", "--db", url]) == 2
    assert main(["rebuild", "--region", "karlsruhe", "--method", "vote", "--no-align", "--db", url]) == 0
    (ka1,) = releases_of("karlsruhe")
    assert releases_of("stuttgart") == []  # --region limited the rebuild
    assert main(["export", "--region", "stuttgart", "--out", str(tmp_path / "st.geojson"), "--db", url]) == 2
    capsys.readouterr()
    assert main(["export", "--region", "karlsruhe", "--out", str(tmp_path / "ka.geojson"), "--db", url]) == 0
    assert "region karlsruhe" in capsys.readouterr().out
    with sessions() as s:
        n_ka1 = sum(not r.provisional for r in q.features_of_release(s, ka1))  # the map: export's main file
    assert len(json.loads((tmp_path / "ka.geojson").read_text())["features"]) == n_ka1 > 0
    with sessions() as s:  # the provisional layer goes to its own file, written even when empty
        n_side = len(q.features_of_release(s, ka1)) - n_ka1
    assert len(json.loads((tmp_path / "ka.provisional.geojson").read_text())["features"]) == n_side

    assert main(["rebuild", "--method", "vote", "--no-align", "--db", url]) == 0  # every region
    ka_releases, (st1,) = releases_of("karlsruhe"), releases_of("stuttgart")
    assert len(ka_releases) == 2
    with sessions() as s:  # each region's parent is its own previous release
        assert q.get_release(s, ka_releases[1]).parent_id == ka1  # type: ignore[union-attr]
        assert q.get_release(s, st1).parent_id is None  # type: ignore[union-attr]
        n_st1 = sum(not r.provisional for r in q.features_of_release(s, st1))
    assert main(["export", "--out", str(tmp_path / "map.geojson"), "--db", url]) == 0  # one file per region
    assert len(json.loads((tmp_path / "map.stuttgart.geojson").read_text())["features"]) == n_st1
    assert (tmp_path / "map.karlsruhe.geojson").exists() and not (tmp_path / "map.geojson").exists()
    mismatch = ["--release", str(st1), "--region", "karlsruhe", "--out", str(tmp_path / "x.geojson")]
    assert main(["export", *mismatch, "--db", url]) == 2

    capsys.readouterr()
    assert main(["releases", "--region", "stuttgart", "--db", url]) == 0
    table = capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith(f"| {st1} ")]
    assert len(rows) == 1 and "| stuttgart |" in rows[0] and "| karlsruhe |" not in table
    assert main(["diff", "--region", "karlsruhe", "--db", url]) == 0
    assert f"release {ka1} -> {ka_releases[1]}" in capsys.readouterr().out
    assert main(["diff", str(ka1), str(st1), "--db", url]) == 2  # two regions: nothing to compare
    assert "different regions" in capsys.readouterr().err

    assert main(["regions", "auto-create", "off", "--db", url]) == 0
    capsys.readouterr()
    assert main(["ingest", str(files["berlin"]), "--db", url]) == EXIT_REJECTED  # every tour rejected
    assert "3 input(s) rejected" in capsys.readouterr().err
    with sessions() as s:
        assert [r.name for r in q.list_regions(s)] == ["karlsruhe", "stuttgart"]
        reasons = list(s.scalars(select(RejectedInput.reason)))
    assert len(reasons) == 3 and all("auto-created regions are disabled" in r for r in reasons)
    assert main(["rejections", "--last", "2", "--db", url]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert len(listing) == 4 and all("auto-created regions are disabled" in line for line in listing[2:])
    assert main(["ingest", str(files["berlin"]), "--limit", "max_tiles=3", "--db", url]) == 2  # usage error


def test_a_missing_model_fails_the_rebuild_instead_of_publishing_vote(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 13: with the shipped model gone, a rebuild without --method published a `vote`
    release (11 features instead of 81) without a word. Now it stops before any flow runs."""
    from pipeline.fusion import neural, registry

    monkeypatch.setattr(neural, "shipped_models_dir", lambda: tmp_path / "no-models")
    registry.cached_method.cache_clear()
    from db import queries as q
    from db.session import make_engine, session_factory
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    city = generate_city(CityConfig(seed=3, size_m=(120.0, 120.0)))
    write_tours_jsonl(
        simulate_tours(city, SimulatorConfig(route_length_m=(100.0, 200.0)), 2, seed=1), tmp_path / "t.jsonl"
    )
    assert main(["ingest", str(tmp_path / "t.jsonl"), "--db", url]) == 0
    try:
        assert main(["rebuild", "--db", url]) == 2
        assert "no trained model" in capsys.readouterr().err
        assert main(["rebuild", "--method", "vote", "--no-align", "--db", url]) == 0  # chosen explicitly
    finally:
        registry.cached_method.cache_clear()
    with session_factory(make_engine(url))() as s:  # the failed rebuild started no release
        releases = [r for region in q.list_regions(s) for r in q.list_releases(s, region.id)]
        assert [r.method for r in releases] == ["vote"]


def test_the_database_password_is_in_no_flow_run_parameter(pg_url: str, tmp_path: Path) -> None:
    """Issue 13: the database URL, password included, was stored in every flow run's parameters
    (readable through the API). Flows now get the URL without it; the password reaches the
    connections through GNMAP_DB_PASSWORD (trust authentication here accepts any password)."""
    import os

    from prefect.client.orchestration import get_client

    from db.session import PASSWORD_VARIABLE, make_engine
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours

    secret = "s3cret-pw-4711"
    url = pg_url.replace("postgres@", f"postgres:{secret}@", 1)
    city = generate_city(CityConfig(seed=11, size_m=(160.0, 160.0)))
    tours = tmp_path / "t.jsonl"
    write_tours_jsonl(simulate_tours(city, SimulatorConfig(route_length_m=(150.0, 300.0)), 2, 3), tours)
    assert main(["ingest", str(tours), "--db", url]) == 0
    assert os.environ[PASSWORD_VARIABLE] == secret
    with get_client(sync_client=True) as client:
        runs = [r for r in client.read_flow_runs() if r.flow_id and "gnmap_test" in json.dumps(r.parameters)]
    assert runs, "the ingest flow run was not found"
    for run in runs:
        shown = json.dumps(run.parameters)
        assert secret not in shown and "postgres@127.0.0.1" in shown
    with make_engine(pg_url).connect() as conn:  # the tours went in through the password-less URL
        assert conn.exec_driver_sql("select count(*) from tours").scalar() == 2


def test_read_only_commands_open_the_database_read_only_and_never_migrate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 13: read-only commands failed on a read-only database file, because every command
    migrated first. Now they open it read-only (SQLite mode=ro), refuse an old schema instead of
    migrating it, and export refuses a release that is not published (it wrote an empty map)."""
    from sqlalchemy import text
    from sqlalchemy.exc import OperationalError

    from db import queries as q
    from db.migrate import downgrade, upgrade
    from db.models import ReleaseKind
    from db.session import make_engine, session_factory
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours

    db_file = tmp_path / "db.sqlite"
    url = f"sqlite:///{db_file}"
    assert main(["releases", "--db", url]) == 2 and not db_file.exists()  # nothing created either
    city = generate_city(CityConfig(seed=3, size_m=(120.0, 120.0)))
    write_tours_jsonl(simulate_tours(city, SimulatorConfig(route_length_m=(100.0, 200.0)), 2, 1), tmp_path / "t.jsonl")
    assert main(["ingest", str(tmp_path / "t.jsonl"), "--db", url]) == 0
    assert main(["rebuild", "--method", "vote", "--no-align", "--db", url]) == 0

    with pytest.raises(OperationalError, match="readonly"), make_engine(url, read_only=True).begin() as conn:
        conn.execute(text("DELETE FROM map_features"))
    engine = make_engine(url)
    downgrade(engine, "0007")
    capsys.readouterr()
    assert main(["releases", "--db", url]) == 2
    assert "gnmap db upgrade" in capsys.readouterr().err
    with engine.connect() as conn:  # not migrated behind the operator's back
        assert conn.exec_driver_sql("select version_num from alembic_version").scalar() == "0007"
    upgrade(engine)
    assert main(["releases", "--db", url]) == 0

    sessions = session_factory(engine)
    with sessions.begin() as s:
        building = q.create_release(s, ReleaseKind.FULL, "vote", q.list_regions(s)[0], None, builder={}).id
    out = tmp_path / "map.geojson"
    capsys.readouterr()
    assert main(["export", "--release", str(building), "--out", str(out), "--db", url]) == 2
    assert "is building, not published" in capsys.readouterr().err and not out.exists()


def test_a_dask_address_needs_the_prefect_server_its_workers_have(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The server a command starts for itself is on this host's loopback, out of the cluster's reach."""
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert main(["rebuild", "--method", "vote", "--dask-address", "tcp://10.0.0.9:8786", "--db", url]) == 2
    assert "set PREFECT_API_URL" in capsys.readouterr().err


def test_a_value_error_inside_a_flow_is_a_failed_command_not_a_usage_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2 means nothing was done; an error raised once a flow runs is exit 1."""

    def broken(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise ValueError("something inside the flow")

    monkeypatch.setattr("flows.service.ingest_file", broken)
    (tmp_path / "t.jsonl").write_text("{}\n")
    assert main(["ingest", str(tmp_path / "t.jsonl"), "--db", f"sqlite:///{tmp_path / 'db.sqlite'}"]) == 1
    assert "ValueError: something inside the flow" in capsys.readouterr().err
    assert main(["ingest", str(tmp_path / "t.jsonl"), "--crs", "EPSG:999999"]) == 2  # checked before the flow
