"""The process environment (pipeline/core/environment.py): privacy defaults and thread counts."""

from __future__ import annotations

import os

import pytest

from pipeline.core.environment import PRIVACY_DEFAULTS, THREADS_VARIABLE, configure_environment, cpu_threads


def test_importing_pipeline_applied_the_privacy_defaults() -> None:
    for key in PRIVACY_DEFAULTS:
        assert key in os.environ


def test_privacy_defaults_never_override_an_explicit_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in PRIVACY_DEFAULTS:
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("DO_NOT_TRACK", "0")  # an operator's explicit choice
    configure_environment()
    assert os.environ["DO_NOT_TRACK"] == "0"
    assert all(os.environ[k] == v for k, v in PRIVACY_DEFAULTS.items() if k != "DO_NOT_TRACK")
    assert os.environ["ORT_DISABLE_TELEMETRY"] == "1" and os.environ["OTEL_SDK_DISABLED"] == "true"


def test_cpu_threads_explicit_or_from_the_affinity(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(THREADS_VARIABLE, " 3 ")
    assert cpu_threads() == 3
    monkeypatch.setenv(THREADS_VARIABLE, "")
    assert cpu_threads() == len(os.sched_getaffinity(0)) >= 1
    monkeypatch.delenv(THREADS_VARIABLE)
    assert cpu_threads() == len(os.sched_getaffinity(0))


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_cpu_threads_refuses_a_bad_setting(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    monkeypatch.setenv(THREADS_VARIABLE, value)
    with pytest.raises(ValueError):
        cpu_threads()
