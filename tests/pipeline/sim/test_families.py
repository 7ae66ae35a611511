"""Noise families (pipeline/sim/families.py): training draws, held-out settings, the held-out family."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.sim.config import SimulatorConfig
from pipeline.sim.families import FAMILIES, training_config


def test_every_held_out_setting_is_valid_and_lies_beyond_the_training_draws() -> None:
    base = SimulatorConfig()
    rng = np.random.default_rng(0)
    for family in FAMILIES.values():
        held = family.held_out_config()
        assert held != base
        draws = [family.training(rng, base) for _ in range(300)]
        beyond = []
        for knob, value in family.held_out.items():
            drawn = [d[knob] for d in draws if knob in d]
            assert drawn, f"{family.name}: {knob} is never drawn in training"
            lo, hi = (min(np.ravel(v)) for v in drawn), (max(np.ravel(v)) for v in drawn)
            beyond.append(min(np.ravel(value)) < min(lo) or max(np.ravel(value)) > max(hi))
        assert any(beyond), f"{family.name}: its held-out setting lies within its training draws"


def test_a_held_out_family_keeps_the_base_values_and_the_other_draws() -> None:
    base = SimulatorConfig()
    everything = training_config(np.random.default_rng(4), base)
    without_pose = training_config(np.random.default_rng(4), base, held_out="pose")
    for f in dataclasses.fields(SimulatorConfig):
        if f.name.startswith("pose_"):
            assert getattr(without_pose, f.name) == getattr(base, f.name)
        else:
            assert getattr(without_pose, f.name) == getattr(everything, f.name)
    assert everything.pose_bias_xy_sigma_m != base.pose_bias_xy_sigma_m
    with pytest.raises(ValueError, match="unknown noise family"):
        training_config(np.random.default_rng(0), base, held_out="weather")
