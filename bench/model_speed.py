"""Model speed benchmark: tiles/s of ONNX Runtime vs PyTorch eager on the same inputs and machine,
model FLOPs per tile, this machine's matrix-multiply rate, and the resulting FLOP floor.

PyTorch eager runs the same architecture (config from the ONNX metadata) with fresh weights:
speed does not depend on the weight values. Both use the same thread count.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from models.config import GNMapConfig
from models.flops import count_flops
from models.gnmap_net import GNMapNet
from pipeline.core.environment import cpu_threads


@dataclass(frozen=True, slots=True)
class SpeedReport:
    model: str
    threads: int
    batch_size: int
    n_tours: int
    gflops_per_tile: float
    matmul_gflops_per_s: float
    floor_tiles_per_s: float
    ort_tiles_per_s: float
    torch_tiles_per_s: float
    #: Another ONNX file of the same network timed in the same rounds (e.g. the previous export).
    baseline_model: str | None = None
    baseline_tiles_per_s: float | None = None
    #: The baseline's own FLOPs per tile (its architecture may differ from the model's).
    baseline_gflops_per_tile: float | None = None

    @property
    def ort_vs_floor(self) -> float:
        return self.floor_tiles_per_s / self.ort_tiles_per_s

    @property
    def speedup(self) -> float | None:
        """ORT tiles/s of the model over the baseline's, both measured in the same rounds."""
        return None if self.baseline_tiles_per_s is None else self.ort_tiles_per_s / self.baseline_tiles_per_s

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {**asdict(self), "ort_vs_floor": self.ort_vs_floor, "speedup": self.speedup}

    def markdown(self) -> str:
        rows = [(self.model, self.ort_tiles_per_s, self.gflops_per_tile)]
        if self.baseline_model is not None and self.baseline_tiles_per_s is not None:
            gflops = self.baseline_gflops_per_tile or self.gflops_per_tile
            rows.insert(0, (f"{self.baseline_model} (baseline)", self.baseline_tiles_per_s, gflops))
        text = (
            "| model | threads | batch x tours | GFLOP/tile | matmul GFLOP/s | floor tiles/s | ORT tiles/s |"
            " PyTorch eager tiles/s | floor / ORT |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
        )
        for name, rate, gflops in rows:
            floor = self.matmul_gflops_per_s / gflops
            eager = f"{self.torch_tiles_per_s:.2f}" if name == self.model else "-"  # eager runs the model's config
            text += (
                f"| {name} | {self.threads} | {self.batch_size} x {self.n_tours} | {gflops:.2f} |"
                f" {self.matmul_gflops_per_s:.0f} | {floor:.1f} | {rate:.2f} | {eager} | {floor / rate:.1f}x |\n"
            )
        if self.speedup is not None:
            text += f"\n{self.model} runs {self.speedup:.2f}x the baseline's tiles/s (same rounds, same inputs).\n"
        return text


def matmul_gflops_per_s(n: int = 1024, repeats: int = 10) -> float:
    """Measured float32 GEMM rate of this machine through torch (the same BLAS the model uses)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    t0 = time.perf_counter()
    for _ in range(repeats):
        torch.mm(a, b)
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


def _time(fn: object, repeats: int) -> float:
    fn()  # type: ignore[operator]
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()  # type: ignore[operator]
    return (time.perf_counter() - t0) / repeats


def _interleaved_median(fns: Sequence[Callable[[], object]], repeats: int, rounds: int) -> list[float]:
    """Seconds per call of each function: ``rounds`` rounds, each timing every function for
    ``repeats`` calls in turn, then the median over rounds. Interleaving keeps a slow spell of a
    shared machine from landing on one contender only."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            times[i].append(_time(fn, repeats))
    return [float(np.median(t)) for t in times]


def run_speed(
    onnx_path: Path,
    batch_size: int = 4,
    n_tours: int = 5,
    repeats: int = 3,
    rounds: int = 5,
    seed: int = 0,
    baseline: Path | None = None,
) -> SpeedReport:
    """Tiles/s of ``onnx_path`` on ONNX Runtime and of the same architecture in PyTorch eager;
    with ``baseline``, also of that ONNX file (an earlier export of the network, read without a
    card: a benchmark input, never served), in the same interleaved rounds."""
    import onnxruntime as ort

    from pipeline.fusion.model_card import load_verified_model
    from pipeline.fusion.neural import OnnxFusion  # noqa: F401  (checks hash and metadata on load)

    model_bytes, card = load_verified_model(onnx_path)
    config = GNMapConfig.from_dict(card.config)
    threads = cpu_threads()
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    h = config.image_size_px
    tours = (rng.random((batch_size, n_tours, config.in_channels, h, h)) < 0.05).astype(np.float32)
    tours[:, :, 3] = 1.0
    mask = np.ones((batch_size, n_tours), dtype=np.float32)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    session = ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])
    net = GNMapNet(config).eval()
    t_tours, t_mask = torch.from_numpy(tours), torch.from_numpy(mask)
    feeds = {"tours": tours, "tour_mask": mask}
    contenders: list[Callable[[], object]] = [
        lambda: session.run(None, feeds),
        lambda: net.predict_proba(t_tours, t_mask),
    ]
    base_flops: float | None = None
    if baseline is not None:
        from models.export import read_onnx_config

        base_session = ort.InferenceSession(str(baseline), opts, providers=["CPUExecutionProvider"])
        contenders.append(lambda: base_session.run(None, feeds))
        base_net = GNMapNet(read_onnx_config(baseline)).eval()
        base_flops = count_flops(base_net, n_tours, batch_size=1).flops_per_tile
    with torch.no_grad():
        seconds = _interleaved_median(contenders, repeats, rounds)
    ort_s, torch_s = seconds[0], seconds[1]
    flops = count_flops(net, n_tours, batch_size=1).flops_per_tile
    rate = matmul_gflops_per_s()
    return SpeedReport(
        model=onnx_path.name,
        threads=threads,
        batch_size=batch_size,
        n_tours=n_tours,
        gflops_per_tile=flops / 1e9,
        matmul_gflops_per_s=rate,
        floor_tiles_per_s=rate * 1e9 / flops,
        ort_tiles_per_s=batch_size / ort_s,
        torch_tiles_per_s=batch_size / torch_s,
        baseline_model=None if baseline is None else baseline.name,
        baseline_tiles_per_s=None if baseline is None else batch_size / seconds[2],
        baseline_gflops_per_tile=None if base_flops is None else base_flops / 1e9,
    )


def write_speed(report: SpeedReport, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "model_speed.json").write_text(json.dumps(report.as_dict(), indent=2) + "\n")
    (out_dir / "model_speed.md").write_text(report.markdown())


def op_profile(onnx_path: Path, batch_size: int = 8, n_tours: int = 12, repeats: int = 3) -> list[tuple[str, float]]:
    """Share of ONNX Runtime kernel time per operator type (its built-in profiler), largest first."""
    import collections
    import tempfile

    import onnxruntime as ort

    from pipeline.fusion.model_card import load_verified_model

    model_bytes, card = load_verified_model(onnx_path)
    config = GNMapConfig.from_dict(card.config)
    h = config.image_size_px
    tours = (np.random.default_rng(0).random((batch_size, n_tours, config.in_channels, h, h)) < 0.05).astype(np.float32)
    tours[:, :, 3] = 1.0
    mask = np.ones((batch_size, n_tours), dtype=np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = cpu_threads()
        opts.enable_profiling = True
        opts.profile_file_prefix = str(Path(tmp) / "ort")
        session = ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])
        for _ in range(repeats):
            session.run(None, {"tours": tours, "tour_mask": mask})
        events = json.loads(Path(session.end_profiling()).read_text())
    per_op: collections.Counter[str] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"]
    total = sum(per_op.values()) or 1
    return [(op, us / total) for op, us in per_op.most_common()]


def op_profile_markdown(shares: list[tuple[str, float]], batch_size: int, n_tours: int, top: int = 8) -> str:
    rows = "".join(f"| {op} | {100 * share:.1f} % |\n" for op, share in shares[:top])
    rest = sum(share for _, share in shares[top:])
    return (
        f"ONNX Runtime kernel time by operator (batch {batch_size} x {n_tours} tours):\n\n"
        f"| operator | share |\n|---|---:|\n{rows}| other | {100 * rest:.1f} % |\n"
    )


def model_flop_floor(onnx_path: Path | None = None) -> dict[str, float]:
    """FLOPs per tile as ``flops_base + flops_per_tour * tours`` for a model (default: the shipped
    one), and this machine's matmul rate: the inputs of the service benchmark's FLOP floor."""
    from pipeline.fusion.model_card import load_verified_model
    from pipeline.fusion.neural import default_model_path

    path = onnx_path or default_model_path()
    if path is None:
        raise FileNotFoundError("no shipped model in models/shipped/")
    _, card = load_verified_model(path)
    net = GNMapNet(GNMapConfig.from_dict(card.config)).eval()
    f1 = count_flops(net, 1).flops_per_tile
    f2 = count_flops(net, 2).flops_per_tile
    torch.set_num_threads(cpu_threads())
    return {"flops_base": 2 * f1 - f2, "flops_per_tour": f2 - f1, "matmul_gflops_per_s": matmul_gflops_per_s()}
