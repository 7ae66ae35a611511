"""A 200 MB JSON Lines file is streamed: bounded memory, good tours in, bad lines recorded."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from db import queries as q
from db.migrate import upgrade
from db.session import make_engine, session_factory
from pipeline.ingest.gnmap_tour import tour_to_json
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from tests.conftest import REPO_ROOT

TARGET_BYTES = 200 * 1024 * 1024
#: Peak resident memory allowed for the ingesting process, bytes. Measured: 0.4-0.6 GB (the
#: interpreter with numpy, shapely, pyproj, SQLAlchemy is ~0.2 GB; the allocator keeps freed line
#: buffers). Reading the 200 MB file whole would hold its text plus ~5x that in Python objects.
MAX_PEAK_RSS_BYTES = 1024 * 1024 * 1024


def test_200_mb_file_streams_with_bounded_memory(tmp_path: Path) -> None:
    city = generate_city(CityConfig(seed=4, size_m=(150.0, 150.0)))
    good = [tour_to_json(t) for t in simulate_tours(city, SimulatorConfig(route_length_m=(100.0, 200.0)), 2, 8)]
    # ~1 MB lines of an unsupported format version: parsed, rejected, recorded, forgotten
    filler = {
        "format": "gnmap-tour/0",
        "vehicle_id": "v",
        "started_at": "2026-12-01T00:00:00Z",
        "frames": [
            {"timestamp_ns": i, "pose": {"lon": 8.4, "lat": 49.0, "heading_deg": 0.0}, "elements": []}
            for i in range(12000)
        ],
    }
    path = tmp_path / "big.jsonl"
    n_bad = 0
    with path.open("w") as f:
        f.write(json.dumps(good[0]) + "\n")
        while f.tell() < TARGET_BYTES:
            f.write(json.dumps({**filler, "tour_id": f"bad-{n_bad}"}) + "\n")
            n_bad += 1
        f.write(json.dumps(good[1]) + "\n")
    assert path.stat().st_size >= TARGET_BYTES
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade(make_engine(url))
    # a fresh process, so its peak RSS is the ingest's alone. VmHWM, not ru_maxrss: Linux carries
    # ru_maxrss over from the forking parent, so after the heavier tests (a loaded model, Dask)
    # the child reported the pytest process's own size (1.6 GB) instead of its own.
    script = (
        "import json, resource, sys; from pathlib import Path; from service.ingest import ingest_file;"
        "from db.session import make_engine, session_factory;"
        f"r = ingest_file(session_factory(make_engine({url!r})), Path({str(path)!r}));"
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM:')];"
        "print(json.dumps({'ingested': r.ingested, 'rejected': len(r.rejected),"
        " 'rss_kb': int(hwm[0].split()[1]) if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert sorted(result["ingested"]) == sorted(t["tour_id"] for t in good)
    assert result["rejected"] == n_bad
    peak = result["rss_kb"] * 1024
    assert peak < MAX_PEAK_RSS_BYTES, f"peak RSS {peak / 1e6:.0f} MB for a {TARGET_BYTES / 1e6:.0f} MB file"
    sessions = session_factory(make_engine(url))
    with sessions() as s:
        assert q.count_tours(s) == 2
        assert len(q.rejections(s)) == n_bad
