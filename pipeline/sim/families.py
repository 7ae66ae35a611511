"""Noise families: groups of simulator knobs that describe one way a tour source can err.

Another simulator, or another fleet, differs from ours not by one noise scale but by *how* it
errs: more ghosts, or ghosts scored as high as real lines; misses per element, per frame or along
whole stretches; a camera offset; a worse GNSS; other frame lengths and point spacing; more class
confusion. Each :class:`NoiseFamily` names the knobs of one such way and two settings of them:

* :meth:`NoiseFamily.training`: a wide random draw, for training episodes
  (:func:`training_config` draws every family but one held out);
* :attr:`NoiseFamily.held_out`: one strong setting beyond the training draws, for the
  held-out-family benchmark (:mod:`bench.families`).

Every family keeps the other knobs at the base config's values, so a family's effect is its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from pipeline.sim.config import SimulatorConfig

Draw = Callable[[np.random.Generator, SimulatorConfig], dict[str, Any]]


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


@dataclass(frozen=True)
class NoiseFamily:
    """Attributes:
    name: short name (``ghosts``, ``misses`` ...).
    description: what it models.
    draw: the training draw: knob -> value, from a random generator and the base config.
    held_out: knob -> value of the strong setting the benchmark tests on.
    """

    name: str
    description: str
    draw: Draw
    held_out: Mapping[str, Any]

    def training(self, rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
        return self.draw(rng, base)

    def held_out_config(self, base: SimulatorConfig | None = None) -> SimulatorConfig:
        """``base`` (default config) with this family at its held-out setting."""
        return replace(base or SimulatorConfig(), **self.held_out)


def _ghosts(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    lo = rng.uniform(2.0, 5.0)
    return {
        "ghost_rate_per_100m": base.ghost_rate_per_100m * _log_uniform(rng, 0.4, 2.5),
        "ghost_line_length_m": (lo, lo + rng.uniform(5.0, 15.0)),
        "ghost_score_beta": (rng.uniform(2.0, 5.0), rng.uniform(3.0, 5.0)),
    }


def _misses(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    return {
        "detection_prob": float(rng.uniform(0.5, 0.85)),
        "flicker_miss_prob": base.flicker_miss_prob * _log_uniform(rng, 0.5, 3.0),
        "range_miss_prob": base.range_miss_prob * _log_uniform(rng, 0.5, 2.0),
        "truncation_prob": float(rng.uniform(0.1, 0.5)),
    }


def _stretch_misses(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    lo = rng.uniform(10.0, 30.0)
    return {"stretch_miss_rate_per_km": float(rng.uniform(0.0, 2.0)), "stretch_miss_length_m": (lo, lo + 40.0)}


def _lateral_offset(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    return {"lateral_offset_sigma_m": float(rng.uniform(0.0, 0.2))}


def _pose(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    names = ("pose_bias_xy_sigma_m", "pose_bias_heading_sigma_deg", "pose_drift_xy_sigma_m")
    names += ("pose_drift_heading_sigma_deg", "pose_jitter_xy_sigma_m")
    return {name: getattr(base, name) * _log_uniform(rng, 0.5, 2.0) for name in names}


def _frames(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    lo = int(rng.integers(10, 21))
    return {"frame_spacing_m": float(rng.uniform(15.0, 45.0)), "resample_points": (lo, lo + int(rng.integers(0, 11)))}


def _confusion(rng: np.random.Generator, base: SimulatorConfig) -> dict[str, Any]:
    return {"confusion_prob": float(rng.uniform(0.0, 0.08))}


#: The families, by name; each held-out setting lies outside its training draws.
FAMILIES: dict[str, NoiseFamily] = {
    f.name: f
    for f in (
        NoiseFamily(
            "ghosts",
            "more and longer ghosts, scored like real elements",
            _ghosts,
            {"ghost_rate_per_100m": 3.0, "ghost_line_length_m": (5.0, 30.0), "ghost_score_beta": (8.0, 2.0)},
        ),
        NoiseFamily(
            "misses",
            "misses per element and per frame, truncated ends",
            _misses,
            {"detection_prob": 0.4, "flicker_miss_prob": 0.1, "range_miss_prob": 0.15, "truncation_prob": 0.6},
        ),
        NoiseFamily(
            "stretch-misses",
            "blind stretches of route",
            _stretch_misses,
            {"stretch_miss_rate_per_km": 4.0, "stretch_miss_length_m": (40.0, 120.0)},
        ),
        NoiseFamily(
            "lateral-offset",
            "a constant lateral offset of a tour's perception (camera calibration)",
            _lateral_offset,
            {"lateral_offset_sigma_m": 0.4},
        ),
        NoiseFamily(
            "pose",
            "GNSS bias, heading bias and drift",
            _pose,
            {
                "pose_bias_xy_sigma_m": 0.75,
                "pose_bias_heading_sigma_deg": 0.75,
                "pose_drift_xy_sigma_m": 0.45,
                "pose_drift_heading_sigma_deg": 0.3,
            },
        ),
        NoiseFamily(
            "frames",
            "frame length and point spacing of the onboard output",
            _frames,
            {"frame_spacing_m": 8.0, "resample_points": (5, 8)},
        ),
        NoiseFamily("confusion", "dividers and boundaries confused", _confusion, {"confusion_prob": 0.2}),
    )
}


def training_config(
    rng: np.random.Generator, base: SimulatorConfig | None = None, held_out: str | None = None
) -> SimulatorConfig:
    """A training episode's config: every family drawn (in :data:`FAMILIES` order, so a seed
    gives one config) except ``held_out``, which stays at ``base``'s values."""
    base = base or SimulatorConfig()
    if held_out is not None and held_out not in FAMILIES:
        raise ValueError(f"unknown noise family {held_out!r}; expected one of {', '.join(FAMILIES)}")
    changes: dict[str, Any] = {}
    for name, family in FAMILIES.items():
        drawn = family.training(rng, base)  # drawn even when held out: the other draws stay the same
        if name != held_out:
            changes.update(drawn)
    return replace(base, **changes)
