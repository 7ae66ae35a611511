"""``gnmap serve`` on a real Prefect server on loopback: ingest emits an event, the event
triggers the ``refuse`` deployment, the nightly ``rebuild`` deployment runs on request; the
runs, their artifacts and the UI page are checked through the Prefect API and headless Chromium.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import tzlocal

from db.migrate import upgrade
from db.session import make_engine
from flows.serve import (
    REBUILD_DEPLOYMENT,
    TRAIN_DEPLOYMENT,
    UPDATE_DEPLOYMENT,
    ServeConfig,
    build_deployments,
    local_timezone_name,
)
from flows.service import ingest_flow
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from review.browser import chromium_available, headless_chromium
from runtime.prefect_server import LocalPrefectServer

CITY = generate_city(CityConfig(seed=13, size_m=(160.0, 160.0)))
BIN = Path(sys.executable).parent


def _wait(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(1.0)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def _client() -> Any:
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _runs_of(deployment_name: str) -> list[Any]:
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterId

    with _client() as client:
        dep = client.read_deployment_by_name(deployment_name)
        return client.read_flow_runs(deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[dep.id])))


def _completed_run(deployment_name: str, timeout_s: float) -> Any:
    def done() -> Any:
        runs = _runs_of(deployment_name)
        failed = [r for r in runs if r.state is not None and r.state.is_final() and not r.state.is_completed()]
        assert not failed, f"{deployment_name}: run {failed[0].name} ended {failed[0].state.type}"
        return next((r for r in runs if r.state is not None and r.state.is_completed()), None)

    return _wait(done, timeout_s, f"a completed run of {deployment_name}")


def _artifacts_of(flow_run_id: Any) -> dict[str, Any]:
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    with _client() as client:
        arts = client.read_artifacts(
            artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[flow_run_id]))
        )
    return {a.key: a for a in arts if a.key}


@pytest.fixture()
def served(prefect_api: LocalPrefectServer, tmp_path: Path) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """``gnmap serve`` as a child process (stopped by its PID), its deployments registered."""
    db_url = f"sqlite:///{tmp_path / 'serve.sqlite'}"
    upgrade(make_engine(db_url))
    env = {
        **os.environ,
        "PREFECT_API_URL": prefect_api.api_url,
        "PREFECT_RUNNER_POLL_FREQUENCY": "2",
        "PREFECT_LOGGING_LEVEL": "INFO",  # the runs' logs go to the server (the suite mutes its own)
        "GNMAP_DATA_DIR": str(tmp_path / "data"),
    }
    log = (tmp_path / "serve.log").open("wb")
    cmd = [str(BIN / "gnmap"), "serve", "--db", db_url, "--method", "vote", "--timezone", "Europe/Berlin"]
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def registered() -> bool:
        assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
        try:
            return len(_runs_of(TRAIN_DEPLOYMENT)) == 0 and len(_runs_of(UPDATE_DEPLOYMENT)) == 0
        except Exception:
            return False

    try:
        _wait(registered, 120, "gnmap serve to register its deployments")
        yield db_url, proc
    finally:
        os.killpg(os.getpgid(proc.pid), signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(os.getpgid(proc.pid), signal.SIGKILL)
        log.close()


def test_deployments_have_the_schedule_and_the_trigger() -> None:
    rebuild, refuse, train = build_deployments(ServeConfig("sqlite:///x.sqlite", "vote", timezone="Europe/Berlin"))
    assert rebuild.name == "nightly" and rebuild.schedules[0].schedule.cron == "0 2 * * *"
    assert rebuild.schedules[0].schedule.timezone == "Europe/Berlin"
    assert refuse.triggers[0].expect == {"gnmap.tours.ingested"}
    assert refuse.parameters["db_url"] == "sqlite:///x.sqlite" and train.name == "on-demand"
    # the triggered run re-fuses the event's region only; by default every region's events match
    assert refuse.triggers[0].parameters == {"region": "{{ event.payload.region }}"}
    assert refuse.triggers[0].match.model_dump() == {"prefect.resource.id": "gnmap.region.*"}
    assert rebuild.parameters["region"] is None  # the nightly rebuild: every region
    one = build_deployments(ServeConfig("sqlite:///x.sqlite", "vote", region="karlsruhe"))
    assert one[0].parameters["region"] == "karlsruhe"
    assert one[1].triggers[0].match.model_dump() == {"prefect.resource.id": "gnmap.region.karlsruhe"}


def test_local_timezone_comes_from_tz_and_falls_back_to_utc() -> None:
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("TZ", "Europe/Berlin")
            tzlocal.reload_localzone()  # tzlocal caches the zone per process
            assert local_timezone_name() == "Europe/Berlin"
            mp.setenv("TZ", ":America/New_York")  # the POSIX ':' prefix
            tzlocal.reload_localzone()
            assert local_timezone_name() == "America/New_York"
            mp.setattr(tzlocal, "get_localzone_name", lambda: None)  # no zone configured anywhere
            assert local_timezone_name() == "UTC"
    finally:
        tzlocal.reload_localzone()  # the machine's own zone again for the other tests


@pytest.mark.slow
def test_ingest_triggers_refuse_and_the_nightly_rebuild_runs_through_the_server(  # type: ignore[no-untyped-def]
    served, prefect_api: LocalPrefectServer, tmp_path: Path
) -> None:
    from prefect.deployments import run_deployment

    db_url, _ = served
    with _client() as client:
        dep = client.read_deployment_by_name(REBUILD_DEPLOYMENT)
        assert dep.schedules[0].schedule.cron == "0 2 * * *"
        assert dep.schedules[0].schedule.timezone == "Europe/Berlin"

    tours = tmp_path / "night.jsonl"
    write_tours_jsonl(simulate_tours(CITY, SimulatorConfig(route_length_m=(150.0, 300.0)), 5, seed=4), tours)
    ingest_flow([str(tours)], db_url)  # emits gnmap.tours.ingested through the server

    refuse = _completed_run(UPDATE_DEPLOYMENT, 240)
    assert any(k.endswith("-summary") and k.startswith("release-") for k in _artifacts_of(refuse.id))
    # the server rendered the trigger's template from the event: the run re-fused that region only
    assert refuse.parameters["region"] == "default" and refuse.parameters["db_url"] == db_url

    rebuild = run_deployment(REBUILD_DEPLOYMENT, timeout=300)
    assert rebuild.state.is_completed(), rebuild.state
    arts = _artifacts_of(rebuild.id)
    summary = next(a for k, a in arts.items() if k.startswith("release-") and k.endswith("-summary"))
    assert summary.type == "table" and "n_features" in str(summary.data)
    assert any(k.endswith("-preview") for k in arts) and any(k.endswith("-features") for k in arts)

    def published_logged() -> bool:
        from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

        with _client() as client:
            logs = client.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[rebuild.id])))
        return any("published" in entry.message for entry in logs)

    _wait(published_logged, 30, "the run's log line 'release N published' on the server")

    if not chromium_available():
        if os.environ.get("CI"):
            pytest.fail("Chromium and ChromeDriver must be installed in CI (.ci/run installs them)")
        pytest.skip("Debian's chromium / chromium-driver are not installed")
    # the run page lists its logs oldest first and renders only the visible ones, so with ~100 task
    # runs the 'published' line is off screen: wait for the run's state, the log is checked above
    shot = _screenshot(f"{prefect_api.url}/v2/runs/flow-run/{rebuild.id}", "Completed", tmp_path, "GNMap release")
    assert shot.stat().st_size > 10_000
    artifact_dir = os.environ.get("GNMAP_TEST_ARTIFACTS")
    if artifact_dir:
        Path(artifact_dir).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(artifact_dir) / "prefect-flow-run.png")


def _screenshot(url: str, expect_text: str, tmp_path: Path, artifact_text: str) -> Path:
    """Open ``url`` in headless Chromium (no network beyond loopback), wait for ``expect_text``
    on the run page, open the run's Artifacts tab and wait for ``artifact_text`` there."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    with headless_chromium(tmp_path / "chromium-profile") as driver:
        driver.get(f"{url}?tab=Artifacts")  # the run page's Artifacts tab
        body = lambda d: d.find_element("tag name", "body").text  # noqa: E731
        try:
            WebDriverWait(driver, 60).until(lambda d: expect_text in body(d))
            WebDriverWait(driver, 30).until(lambda d: artifact_text in body(d))
            assert "V1 UI will be removed" not in body(driver)  # the current UI, not the old one
        except TimeoutException:
            driver.save_screenshot(str(tmp_path / "timeout.png"))  # what the page showed instead
            pytest.fail(f"{url}: no {expect_text!r} / {artifact_text!r} on the page; it shows:\n{body(driver)[:3000]}")
        time.sleep(1.5)  # let the cards render
        path = tmp_path / "prefect-flow-run.png"
        driver.save_screenshot(str(path))
        return path
