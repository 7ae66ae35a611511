"""Joint vs partitioned tour alignment on procedural cities (wall time, peak memory, agreement).

    gnmap bench alignment-blocks --sizes-km2 1 4 --block-size-m 256

Per city size (km^2): a procedural city and ~5 tours per tile as in ``gnmap bench perf``
(``routes_covering(city, 5.0)``), simulated and projected once in this process; then each
estimate runs in a fresh process (so its peak resident memory, VmHWM, is the alignment's plus
the loaded tours'; CPU seconds too, as the machine may be shared). The partitioned run also
reports its number of blocks and the largest block's working set in samples. Agreement: RMS
over all tours' element vertices of the distance between the two corrections applied to them.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import pickle
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.align.blocks import plan_blocks
from pipeline.align.config import AlignmentConfig
from pipeline.align.correction import PoseCorrection
from pipeline.align.estimator import align_tours
from pipeline.align.model import build_tour_model
from pipeline.align.samples import build_tour_samples


def _simulate(size_km2: float, seed: int, path: Path) -> int:
    from pipeline.core.projection import Projector, project_to_world
    from pipeline.sim.config import SimulatorConfig
    from pipeline.sim.maps.procedural import CityConfig, generate_city
    from pipeline.sim.routes import routes_covering
    from pipeline.sim.simulate import simulate_tours

    edge_m = 1000.0 * math.sqrt(size_km2)
    city = generate_city(CityConfig(seed=seed, size_m=(edge_m, edge_m)))
    sim = SimulatorConfig()
    tours = simulate_tours(city, sim, routes_covering(city, 5.0, sim), seed=seed)
    projector = Projector(city.crs)
    world = [project_to_world(t, projector) for t in tours]
    path.write_bytes(pickle.dumps(world))
    return len(world)


def _vm_hwm_mb() -> float:
    with open("/proc/self/status") as f:
        line = next(x for x in f if x.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024.0


def _run(tours_path: str, block_size_m: float | None, queue: Any) -> None:
    """Child process: load the tours, align, report time, VmHWM and (partitioned) the plan's size."""
    world = pickle.loads(Path(tours_path).read_bytes())
    config = replace(AlignmentConfig(), block_size_m=block_size_m)
    t0, c0 = time.perf_counter(), time.process_time()
    corrections = align_tours(world, config)
    wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    hwm_mb = _vm_hwm_mb()
    samples = [build_tour_samples(t, build_tour_model(t, config), config) for t in world]
    plan = plan_blocks(samples, config)
    queue.put(
        {
            "wall_s": wall_s,
            "cpu_s": cpu_s,
            "vm_hwm_mb": hwm_mb,
            "blocks": len(plan),
            "largest_working_set": plan.largest_working_set,
            "samples": sum(len(s) for s in samples),
            "corrections": [c.as_dict() for c in corrections],
        }
    )


def _in_child(tours_path: Path, block_size_m: float | None) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run, args=(str(tours_path), block_size_m, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return dict(out)


def correction_difference_rms_m(world: list[Any], a: list[PoseCorrection], b: list[PoseCorrection]) -> float:
    """RMS over all element vertices of the distance between the two corrections applied to them."""
    ss, n = 0.0, 0
    for tour, ca, cb in zip(world, a, b, strict=True):
        if not tour.elements:
            continue
        pts = np.concatenate([e.xy_m for e in tour.elements])
        ss += float(((ca.apply(pts) - cb.apply(pts)) ** 2).sum())
        n += len(pts)
    return math.sqrt(ss / max(n, 1))


def run_comparison(sizes_km2: list[float], block_size_m: float, seed: int) -> None:
    """Print the table (module docstring): the joint and the partitioned run per city size."""
    print(
        "| km^2 | tours | samples | run | blocks | largest block | wall s | CPU s | VmHWM MB | same status | diff m |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes_km2:
            path = Path(tmp) / f"tours-{size}.pkl"
            n_tours = _simulate(size, seed, path)
            world = pickle.loads(path.read_bytes())
            joint = _in_child(path, None)
            part = _in_child(path, block_size_m)
            cj = [PoseCorrection.from_dict(c) for c in joint["corrections"]]
            cp = [PoseCorrection.from_dict(c) for c in part["corrections"]]
            same = [c.status for c in cj] == [c.status for c in cp]
            diff = correction_difference_rms_m(world, cj, cp)
            for name, r in (("joint", joint), (f"{block_size_m:g} m blocks", part)):
                print(
                    f"| {size:g} | {n_tours} | {r['samples']} | {name} | {r['blocks']} | {r['largest_working_set']} "
                    f"| {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {r['vm_hwm_mb']:.0f} | {same} | {diff:.1e} |",
                    flush=True,
                )
