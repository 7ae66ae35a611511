"""The README's command lines work as written: a user's session through them, in a fresh
directory, on the default database (``data/gnmap.sqlite``), each line filled in where the README
has a placeholder. Every command line of the README's table is either run here or names the test
that runs it (the long benchmarks, training, the server, a Dask cluster, ...)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
TESTS = Path(__file__).resolve().parent

#: (the command line as the README has it, the line run: its placeholders filled in). The
#: simulated city is small (200 m, 6 tours), which the README's line leaves to the defaults.
SESSION: list[tuple[str, str]] = [
    ("gnmap --version", "--version"),
    ("gnmap completion bash", "completion bash"),
    ("gnmap db upgrade", "db upgrade"),
    (
        "gnmap simulate --map procedural\\|karlsruhe-A\\|FILE.osm --out tours.jsonl [--gt-out gt.geojson]",
        "simulate --map procedural --out tours.jsonl --gt-out gt.geojson --city-size-m 200 --tours 6 --seed 1",
    ),
    ("gnmap regions", "regions"),
    ("gnmap ingest FILES... [--limit NAME=VALUE]", "ingest tours.jsonl"),
    ("gnmap rejections [--last N]", "rejections --last 5"),
    ("gnmap models", "models"),
    ("gnmap rebuild [--no-align] [--cold-start] [--json]", "rebuild"),
    ("gnmap releases", "releases"),
    ("gnmap export --format geojson\\|gpkg --out FILE", "export --format geojson --out out/map.geojson"),
    ("gnmap export --format geojson\\|gpkg --out FILE", "export --format gpkg --out out/map.gpkg"),
    (
        "gnmap evaluate --pred PRED.geojson --gt MAP(.osm\\|.geojson) [--region R.geojson] [--json]",
        "evaluate --pred out/map.geojson --gt gt.geojson --json",
    ),
    (
        "gnmap simulate --map procedural\\|karlsruhe-A\\|FILE.osm --out tours.jsonl [--gt-out gt.geojson]",
        "simulate --map procedural --out more.jsonl --city-size-m 200 --tours 2 --seed 2",
    ),
    ("gnmap ingest FILES... [--limit NAME=VALUE]", "ingest more.jsonl"),
    ("gnmap refuse [--no-align] [--json]", "refuse --json"),
    ("gnmap diff [A B]", "diff"),
    ("gnmap changes list [--release ID] [--all] [--json]", "changes list --json"),
    ("gnmap regions freshness NAME [--set NAME=VALUE] [--reset]", "regions freshness default"),
    ("gnmap view [--release ID] [--region NAME] [--port P] [--screenshot PNG]", "view --screenshot out/view.png"),
]

#: The README's other command lines and the test that runs each (long, or a server of its own).
ELSEWHERE: dict[str, str] = {
    "gnmap demo": "flows/test_demo.py",
    "gnmap bench quality [--quick] [--no-sweep]": "bench/test_quality.py",
    "gnmap bench families [--models DIR] [--model M] [--family NAME] [--update]": "bench/test_families.py",
    "gnmap bench crossing-groups [--fuse]": "bench/test_crossing_groups.py",
    "gnmap bench length-loss [--map SPEC] [--route-length-m MIN MAX]": "bench/test_length_loss.py",
    "gnmap bench freshness [--quick] [--map SPEC] [--family NAME] [--no-maps] [--set NAME=VALUE] [--nights N]": (
        "bench/test_freshness.py"
    ),
    "gnmap bench reproduce --model NEW.onnx": "bench/test_reproduce.py",
    "gnmap bench incremental-alignment [--quick]": "bench/test_incremental_alignment.py",
    "gnmap bench alignment-blocks [--sizes-km2 1 4]": "bench/test_alignment_blocks.py",
    "gnmap bench model-speed [--model M] [--baseline OLD.onnx] [--ops]": "cli/test_models.py",
    "gnmap bench overhead": "bench/test_command_overhead.py",
    "gnmap bench view [--sizes-km2 1 16]": "bench/test_view_scale.py",
    "gnmap bench perf [--sizes-km2 1 4 16]": "bench/test_perf.py",
    "gnmap bench perf --cluster [--sizes-km2 1 4] [--workers 1 2]": "bench/test_perf_cluster.py",
    "gnmap train --preset tiny\\|small\\|default [--no-pretraining] [--no-prefect]": "flows/test_train_flow.py",
    "gnmap models approve PATH": "cli/test_models.py",
    "gnmap rebuild\\|refuse\\|serve --model PATH": "cli/test_models.py",
    "gnmap models reexport [PATH ...]": "cli/test_models.py",
    "gnmap models calibrate [PATH]": "cli/test_models.py",
    "gnmap regions add NAME --bbox LON_MIN LAT_MIN LON_MAX LAT_MAX [--crs EPSG:...]": "cli/test_service.py",
    "gnmap regions auto-create on\\|off": "cli/test_service.py",
    "gnmap rebuild\\|refuse\\|releases\\|export\\|diff --region NAME": "cli/test_service.py",
    "gnmap rebuild\\|refuse --dask-address tcp://HOST:PORT": "flows/test_dask.py",
    'gnmap serve [--cron "0 2 * * *"] [--timezone TZ]': "flows/test_serve.py",
    "gnmap server start\\|status\\|stop": "runtime/test_background_server.py",
    "gnmap changes confirm\\|reject ID --by NAME [--comment TEXT]": "service/test_changes.py",
}


def _documented() -> list[str]:
    table = README.read_text().split("## Commands", 1)[1].split("## Configuration", 1)[0]
    return re.findall(r"`(gnmap [^`]*)`", table)


def test_every_command_line_of_the_readme_is_run_here_or_by_the_test_it_names() -> None:
    documented = _documented()
    assert len(documented) > 30
    run_here = {line for line, _ in SESSION}
    missing = [line for line in documented if line not in run_here and line not in ELSEWHERE]
    assert not missing, f"README command lines that no test runs: {missing}"
    stale = [line for line in [*run_here, *ELSEWHERE] if line not in documented]
    assert not stale, f"lines no longer in the README: {stale}"
    absent = [path for path in ELSEWHERE.values() if not (TESTS / path).is_file()]
    assert not absent, f"named tests that do not exist: {absent}"


@pytest.mark.usefixtures("prefect_api", "built_page", "chromium")
def test_a_session_through_the_readmes_commands_as_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    for name in ("GNMAP_DB_URL", "GNMAP_DATA_DIR"):
        monkeypatch.delenv(name, raising=False)
    outputs = {}
    for documented, line in SESSION:
        try:
            code = main(shlex.split(line))
        except SystemExit as done:  # argparse's --version exits
            code = int(done.code or 0)
        out = capsys.readouterr()
        assert code == 0, f"`gnmap {line}` (README: `{documented}`) exited {code}:\n{out.out}\n{out.err}"
        outputs[line] = out.out
    assert (tmp_path / "data" / "gnmap.sqlite").is_file()  # the documented default database
    assert outputs["--version"].startswith("gnmap ")
    assert "-F _gnmap gnmap" in outputs["completion bash"]
    scores = json.loads(outputs["evaluate --pred out/map.geojson --gt gt.geojson --json"])
    assert scores["F1"] > 0.5
    assert all(json.loads(row) for row in outputs["changes list --json"].splitlines())  # JSON Lines, one per change
    for written in ("map.geojson", "map.provisional.geojson", "map.changes.geojson", "map.gpkg", "map.png", "view.png"):
        assert (tmp_path / "out" / written).stat().st_size > 0, written
