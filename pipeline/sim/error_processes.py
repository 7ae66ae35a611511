"""Seeded error processes: smooth random processes along an arc length, and a tour's pose error
(bias + smooth drift + white jitter)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.core.elements import FloatArray
from pipeline.sim.config import SimulatorConfig

#: Number of random Fourier features of the smooth random processes (drift, vertex jitter).
N_FEATURES = 16


def smooth_process(
    s_m: FloatArray,
    sigma: float,
    corr_length_m: float,
    n_dims: int,
    rng: np.random.Generator,
    period_m: float | None = None,
) -> FloatArray:
    """A smooth stationary Gaussian-like process sampled at positions ``s_m`` (metres).

    Random Fourier features of a squared-exponential kernel: ``sigma * sqrt(2/K) * sum_k
    cos(w_k s + phi_k)``, ``w_k ~ N(0, 1/corr_length^2)``, so the marginal std is ``sigma`` and
    the correlation at lag ``d`` is ``exp(-d^2 / (2 corr_length^2))``. With ``period_m`` the
    frequencies snap to multiples of ``2 pi / period_m`` (closed rings stay continuous).
    The random draws do not depend on ``sigma`` (sweeps scale the same realisation).

    Returns:
        (len(s_m), n_dims) values in the unit of ``sigma``.
    """
    omega = rng.standard_normal((n_dims, N_FEATURES)) / corr_length_m
    phase = rng.uniform(0.0, 2.0 * math.pi, (n_dims, N_FEATURES))
    if period_m is not None and period_m > 0:
        base = 2.0 * math.pi / period_m
        omega = np.round(omega / base) * base
    s = np.asarray(s_m, dtype=np.float64)
    values = np.cos(s[:, None, None] * omega[None] + phase[None]).sum(axis=2)
    return sigma * math.sqrt(2.0 / N_FEATURES) * values


def pose_error_along(
    arc_m: FloatArray, config: SimulatorConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Pose error of a tour at route distances ``arc_m``: bias + smooth drift + white jitter.

    ``config`` must be :meth:`SimulatorConfig.resolved`. Returns ``(error, bias)``: (F, 3) and
    (3,) as (dx_m, dy_m, dheading_deg) in CRS metres and degrees of grid heading.
    """
    sig_xy = np.array([config.pose_bias_xy_sigma_m, config.pose_bias_xy_sigma_m, config.pose_bias_heading_sigma_deg])
    bias = rng.standard_normal(3) * sig_xy
    drift_xy = smooth_process(arc_m, config.pose_drift_xy_sigma_m, config.pose_drift_corr_length_m, 2, rng)
    drift_h = smooth_process(arc_m, config.pose_drift_heading_sigma_deg, config.pose_drift_corr_length_m, 1, rng)
    jitter_sig = np.array(
        [config.pose_jitter_xy_sigma_m, config.pose_jitter_xy_sigma_m, config.pose_jitter_heading_sigma_deg]
    )
    jitter = rng.standard_normal((len(arc_m), 3)) * jitter_sig
    return bias + np.column_stack([drift_xy, drift_h]) + jitter, bias
