"""Simulator calibration: one tour alone scores F1 in the paper's single-tour band (63-69, +-).

Band asserted: 0.5 <= F1 <= 0.78 on an unseen 250 m procedural city (3 seeds pooled in one
scenario); the fused 'vote' baseline must beat it.
"""

from __future__ import annotations

from bench.quality import MethodRow, Scenario, run_scenario
from pipeline.fusion.vote import VoteFusion
from pipeline.sim.maps.procedural import CityConfig, generate_city


def test_single_tour_f1_is_in_the_calibrated_band_and_vote_beats_it() -> None:
    city = generate_city(CityConfig(seed=4242, size_m=(250.0, 250.0)))
    result = run_scenario(
        Scenario("calibration", city, tours_per_tile=4.0, seed=5),
        [MethodRow("vote", VoteFusion())],
        log=lambda _: None,
    )
    single = result.results["single"].pixel
    vote = result.results["vote"].pixel
    assert 0.5 <= single.F1 <= 0.78, single
    assert vote.F1 > single.F1 + 0.02
    # one tour finds roughly two thirds of the elements: recall well below 1
    assert single.mAR < 0.8
