"""What a flow command costs before and around its work, with the background Prefect server up
and with a server per command (``GNMAP_PREFECT_SERVER=temporary``, what every command paid before
the background server): ``gnmap bench overhead``.

Every step runs the installed ``gnmap`` as a child process, in a fresh data directory, with no
``PREFECT_API_URL``, as a user runs it. "Before work" is the time from launching the command to
its flow run's start, read from the flow's first log line (both clocks are this machine's).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path


@dataclass(frozen=True, slots=True)
class OverheadReport:
    tours: int
    repeats: int
    server_start_s: float
    ingest_new_s: float
    ingest_noop_s: float
    before_work_s: float
    ingest_noop_temporary_s: float
    before_work_temporary_s: float
    #: ``python -c "import flows.service"`` (Prefect, the database layer, the pipeline), median.
    import_s: float

    def markdown(self) -> str:
        return (
            "| step | whole command (s) | before its flow starts (s) |\n|---|---:|---:|\n"
            f"| `gnmap server start` (once; a new server) | {self.server_start_s:.1f} | - |\n"
            f"| `gnmap ingest` of {self.tours} new tours, the server up | {self.ingest_new_s:.1f} | - |\n"
            f"| `gnmap ingest` of known tours (no work), the server up, median of {self.repeats}"
            f" | {self.ingest_noop_s:.1f} | {self.before_work_s:.1f} |\n"
            "| the same with `GNMAP_PREFECT_SERVER=temporary` (a server per command)"
            f" | {self.ingest_noop_temporary_s:.1f} | {self.before_work_temporary_s:.1f} |\n"
            f'| of which: importing the flows\' modules (`python -c "import flows.service"`), median of'
            f" {self.repeats} | {self.import_s:.1f} | - |\n"
        )


def _gnmap() -> str:
    return str(Path(sys.executable).with_name("gnmap"))


def _timed(args: list[str], env: dict[str, str], cwd: Path) -> tuple[float, float, subprocess.CompletedProcess[str]]:
    """(launch POSIX time, wall seconds, result) of one ``gnmap`` command; raises if it fails."""
    launched = time.time()
    t0 = time.perf_counter()
    result = subprocess.run([_gnmap(), *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if result.returncode != 0:
        raise RuntimeError(f"gnmap {' '.join(args)} exited {result.returncode}: {result.stderr[-2000:]}")
    return launched, wall, result


def run_overhead(tours: int = 12, repeats: int = 3, seed: int = 0) -> OverheadReport:
    from pipeline.ingest.gnmap_tour import write_tours_jsonl
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.simulate import simulate_tours
    from runtime.prefect_server import stop_background_server

    with tempfile.TemporaryDirectory(prefix="gnmap-overhead-") as tmp:
        work = Path(tmp)
        city = generate_city(CityConfig(seed=7, size_m=(400.0, 400.0)))
        tour_file = work / "tours.jsonl"
        write_tours_jsonl(simulate_tours(city, SimulatorConfig(), tours, seed), tour_file)
        env = {
            **os.environ,
            "GNMAP_DATA_DIR": str(work / "data"),
            "PREFECT_HOME": str(work / "client"),
            "PREFECT_LOGGING_LEVEL": "INFO",  # the flow's start line
        }
        for name in ("PREFECT_API_URL", "GNMAP_PREFECT_SERVER", "GNMAP_DB_URL"):
            env.pop(name, None)
        home = work / "data" / "prefect"
        try:
            _, server_start_s, _ = _timed(["server", "start", "--port", "0"], env, work)
            _, ingest_new_s, _ = _timed(["ingest", str(tour_file)], env, work)
            walls, before = [], []
            for _ in range(repeats):
                launched, wall, result = _timed(["ingest", str(tour_file)], env, work)
                walls.append(wall)
                before.append(_flow_start(result.stderr + result.stdout, launched) - launched)
            temporary = {**env, "GNMAP_PREFECT_SERVER": "temporary"}
            launched, temp_wall, result = _timed(["ingest", str(tour_file)], temporary, work)
            temp_before = _flow_start(result.stderr + result.stdout, launched) - launched
        finally:
            stop_background_server(home)
        imports = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import flows.service"], env=env, cwd=work, check=True, timeout=120)
            imports.append(time.perf_counter() - t0)
    return OverheadReport(
        tours=tours,
        repeats=repeats,
        server_start_s=server_start_s,
        ingest_new_s=ingest_new_s,
        ingest_noop_s=statistics.median(walls),
        before_work_s=statistics.median(before),
        ingest_noop_temporary_s=temp_wall,
        before_work_temporary_s=temp_before,
        import_s=statistics.median(imports),
    )


def _flow_start(output: str, launched: float) -> float:
    """The POSIX time of the "Beginning flow run" log line: the flow has its run on the server and
    starts its first task (Prefect prints HH:MM:SS.fff in local time; the date is the launch's)."""
    for line in output.splitlines():
        if "Beginning flow run" in line:
            clock = line.split("|", 1)[0].strip()
            day = datetime.fromtimestamp(launched).strftime("%Y-%m-%d")
            return datetime.strptime(f"{day} {clock}", "%Y-%m-%d %H:%M:%S.%f").timestamp()
    raise RuntimeError("the command logged no flow run start")


def write_overhead(report: OverheadReport, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "command_overhead.json").write_text(json.dumps(asdict(report), indent=2) + "\n")
    header = (
        "# Command overhead (`gnmap bench overhead`)\n\n"
        "Each step is the installed `gnmap` in a child process, a fresh data directory, no"
        " `PREFECT_API_URL`. Before its flow starts: from launching the command to its flow run's"
        ' "Beginning flow run" log line (imports, checks, the server, the run\'s creation); the work'
        " follows.\n\n"
    )
    (out / "command_overhead.md").write_text(header + report.markdown())
