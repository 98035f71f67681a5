"""Block averaging against the closed form of an AR(1) series, and the low-pass filter."""

import numpy as np
import pytest

from diffdem.statistics import block_sem, lowpass


def test_block_sem_of_white_noise_is_std_over_sqrt_n():
    x = np.random.default_rng(0).normal(size=2**14)
    est = block_sem(x)
    assert est.sem == pytest.approx(1 / np.sqrt(x.size), rel=0.25)


def test_block_sem_of_a_correlated_series_matches_the_closed_form():
    """AR(1), x_k = phi x_{k-1} + e_k: var(mean) ~ sigma_x^2 / n * (1 + phi) / (1 - phi)."""
    phi, n = 0.95, 2**16
    rng = np.random.default_rng(1)
    e = rng.normal(size=n)
    x = np.empty(n)
    x[0] = e[0] / np.sqrt(1 - phi**2)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + e[k]
    exact = np.sqrt(1 / (1 - phi**2) / n * (1 + phi) / (1 - phi))
    est = block_sem(x)
    naive = x.std() / np.sqrt(n)
    assert est.sem == pytest.approx(exact, rel=0.3)
    assert est.sem > 4 * naive and est.converged and est.block_length >= 64


def test_lowpass_keeps_the_mean_and_removes_fast_noise():
    t = np.arange(20000) / 10000.0  # 10 kHz
    rng = np.random.default_rng(2)
    x = -2.0 + 0.3 * np.sin(2 * np.pi * 5 * t) + rng.normal(size=t.size)
    y = lowpass(x, 10000.0, 100.0)
    assert y.mean() == pytest.approx(x.mean(), abs=1e-3)
    assert np.std(y - (-2.0 + 0.3 * np.sin(2 * np.pi * 5 * t))) < 0.15
