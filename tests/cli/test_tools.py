"""The tool commands (cli/tools.py): simulate and evaluate, run in-process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli import main
from tests.conftest import SHARED_DATA

# The commands' flows report to the session's Prefect server (a command starts its own only when
# none is configured: tests/runtime/test_prefect_server.py).
pytestmark = pytest.mark.usefixtures("prefect_api")

KARLSRUHE_OSM = SHARED_DATA / "lanelet2_karlsruhe" / "mapping_example.osm"


def test_simulate_writes_valid_tours_and_ground_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.ingest.reader import iter_tour_file

    out, gt = tmp_path / "tours.jsonl", tmp_path / "gt.geojson"
    assert main(["simulate", "--city-size-m", "150", "--tours", "3", "--out", str(out), "--gt-out", str(gt)]) == 0
    tours = list(iter_tour_file(out))
    assert len(tours) == 3 and all(not isinstance(t, Exception) for t in tours)
    assert json.loads(gt.read_text())["type"] == "FeatureCollection"
    assert "wrote 3 tours" in capsys.readouterr().out


def test_evaluate_a_map_against_itself_is_perfect(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt = tmp_path / "gt.geojson"
    main(["simulate", "--city-size-m", "150", "--tours", "1", "--out", str(tmp_path / "t.jsonl"), "--gt-out", str(gt)])
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(gt), "--gt", str(gt), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["F1"] == pytest.approx(1.0, abs=1e-9)
    assert set(report["AP"]) == {"ped_crossing", "divider", "boundary"}
    chamfer = report["chamfer"]
    present = [c for c, n in chamfer["n_gt"].items() if n > 0]
    assert present and all(chamfer["AP_mean"][c] == pytest.approx(1.0, abs=1e-9) for c in present)
    # MapTR's mAP: a category without ground truth in this small city counts as AP 0
    assert chamfer["mAP"] == pytest.approx(len(present) / 3, abs=1e-9)


def test_evaluate_reports_a_clear_error_for_a_bad_prediction(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gt = tmp_path / "gt.geojson"
    main(["simulate", "--city-size-m", "150", "--tours", "1", "--out", str(tmp_path / "t.jsonl"), "--gt-out", str(gt)])
    bad = tmp_path / "bad.geojson"
    bad.write_text(
        '{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"category": "lane"},'
        ' "geometry": {"type": "LineString", "coordinates": [[8.4, 49.0], [8.4001, 49.0]]}}]}'
    )
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(bad), "--gt", str(gt)]) == 2
    assert "lane" in capsys.readouterr().err


@pytest.mark.shared_data
@pytest.mark.skipif(not KARLSRUHE_OSM.exists(), reason="../shared/data is not available")
def test_evaluate_against_the_lanelet2_map_with_a_region(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.core.projection import Projector
    from pipeline.ingest.geojson_maps import vector_map_to_geojson
    from pipeline.sim.maps.lanelet2 import read_lanelet2_osm

    road_map = read_lanelet2_osm(KARLSRUHE_OSM)
    pred = tmp_path / "pred.geojson"
    pred.write_text(json.dumps(vector_map_to_geojson(road_map.elements, Projector(road_map.crs))))
    region = tmp_path / "region.geojson"
    lon0, lat0 = 8.4160, 49.0030  # a box around part of patch A
    ring = [[lon0, lat0], [lon0 + 0.006, lat0], [lon0 + 0.006, lat0 + 0.003], [lon0, lat0 + 0.003], [lon0, lat0]]
    region.write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    assert main(["evaluate", "--pred", str(pred), "--gt", str(KARLSRUHE_OSM), "--region", str(region), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["F1"] == pytest.approx(1.0, abs=1e-9)
    assert 0 < report["n_tiles"] < 100
