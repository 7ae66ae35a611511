"""The committed benchmark commands: ``gnmap bench quality`` and the issue-2 ``gnmap demo``.

Test scenarios (all held out from training), :func:`scenarios`:
    * ``karlsruhe-A``: the Karlsruhe test patch (real Lanelet2 map), when the file is available;
    * ``av2-pittsburgh``: a real Argoverse 2 map of Pittsburgh (another source, format and
      labelling convention; no training run sees it), when the file is available;
    * ``procedural-unseen``: a procedural city with a seed no training run uses.

Validation scenarios, :func:`validation_scenarios`: two other unseen procedural cities, one at
the nominal noise and one at 1.5 x. Choosing between training recipes is scored there
(``gnmap bench reproduce --split validation``), so that the test scenarios stay a test.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from bench.quality import (
    MethodRow,
    Scenario,
    ScenarioResult,
    markdown_report,
    run_scenario,
    write_results,
)
from pipeline.fusion.registry import classic_method
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.av2 import read_av2_map_archive
from pipeline.sim.maps.karlsruhe import load_karlsruhe
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.maps.real_maps import AV2_PITTSBURGH, KARLSRUHE, locate_real_map

#: Seed of the held-out procedural city (training cities draw their seeds from other streams).
UNSEEN_CITY_SEED = 90210
#: (city seed, simulator noise_scale) of the validation scenarios; also unseen in training.
VALIDATION_CITIES: tuple[tuple[int, float], ...] = ((4242, 1.0), (5151, 1.5))


def available_models() -> dict[str, Path]:
    """Shipped ONNX models by row name (``gnmap w/ pretraining`` ...), if present."""
    from pipeline.fusion.neural import shipped_models

    return shipped_models()


def classic_methods() -> list[MethodRow]:
    """``vote`` and ``gmm``, each with its shipped confidence model where there is one."""
    return [MethodRow("vote", classic_method("vote")), MethodRow("gmm", classic_method("gmm"))]


def model_methods(with_alignment: bool = True) -> list[MethodRow]:
    from pipeline.fusion.neural import ALIGNED_MODEL_ROWS, OnnxFusion

    specs: list[MethodRow] = []
    for row, path in available_models().items():
        fusion = OnnxFusion(path)
        specs.append(MethodRow(row, fusion))
        if with_alignment and row in ALIGNED_MODEL_ROWS:
            specs.append(MethodRow(f"{row} + alignment", fusion, aligned=True))
    return specs


def scenarios(quick: bool = False, log: Callable[[str], None] = print) -> list[Scenario]:
    out: list[Scenario] = []
    try:
        locate_real_map(KARLSRUHE)
        (test_patch,) = load_karlsruhe("test")
        out.append(Scenario("karlsruhe-A", test_patch))
    except FileNotFoundError as exc:
        log(f"skipping the Karlsruhe test patch: {exc}")
    try:
        out.append(Scenario("av2-pittsburgh", read_av2_map_archive(locate_real_map(AV2_PITTSBURGH))))
    except FileNotFoundError as exc:
        log(f"skipping the Argoverse 2 validation city: {exc}")
    size = 300.0 if quick else 600.0
    city = generate_city(CityConfig(seed=UNSEEN_CITY_SEED, size_m=(size, size)))
    out.append(Scenario("procedural-unseen", city))
    return out


def validation_scenarios(quick: bool = False) -> list[Scenario]:
    """The validation cities (module docstring), 500 m square (300 m with ``quick``)."""
    size = 300.0 if quick else 500.0
    return [
        Scenario(
            f"validation-{seed}",
            generate_city(CityConfig(seed=seed, size_m=(size, size))),
            seed=seed,
            simulator=SimulatorConfig(noise_scale=noise_scale),
        )
        for seed, noise_scale in VALIDATION_CITIES
    ]


def real_calibration_scenarios(log: Callable[[str], None] = print) -> list[Scenario]:
    """Real maps that confidence models are also fitted on (:mod:`bench.calibrate`): the
    Karlsruhe training patches that can be driven (B, D), when the file is available. The
    validation cities are procedural; on real maps the fused elements are more often real at the
    same support, so a fit on procedural cities alone is underconfident there. No test row uses
    these patches (the model's training does)."""
    try:
        locate_real_map(KARLSRUHE)
        patches = load_karlsruhe("train")
    except FileNotFoundError as exc:
        log(f"fitting on the procedural validation cities only: {exc}")
        return []
    return [Scenario(m.name, m, seed=3030 + i) for i, m in enumerate(patches) if m.lanes]


def _record_in_model_cards(results: list[ScenarioResult]) -> None:
    """Each shipped model's rows of the (non-quick) table go into its card."""
    from pipeline.fusion.model_card import update_card_quality

    for row, path in available_models().items():
        quality = {
            r.name: {k: r.results[k].as_dict() for k in r.results if k == row or k.startswith(row + " +")}
            for r in results
        }
        quality["command"] = "gnmap bench quality"
        update_card_quality(path, quality)


def run_quality_suite(
    out_dir: Path, quick: bool = False, sweep: bool = True, log: Callable[[str], None] = print
) -> list[ScenarioResult]:
    """The quality table (and the robustness sweep), written to ``out_dir``."""
    methods = classic_methods() + model_methods()
    results = [run_scenario(s, methods, log=log) for s in scenarios(quick, log)]
    json_path, md_path = write_results(results, out_dir)
    log(markdown_report(results))
    log(f"wrote {json_path} and {md_path}")
    if not quick:
        _record_in_model_cards(results)
    if sweep:
        from bench.sweep import run_sweep

        run_sweep(out_dir, quick=quick, log=log)
    return results
