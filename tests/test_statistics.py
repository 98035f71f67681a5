"""Block averaging against the closed form of an AR(1) series, the low-pass filter, pooling
independent runs and comparing two means within a tolerance."""

import numpy as np
import pytest

from diffdem.statistics import block_sem, compare_means, lowpass, pool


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


def test_pooling_runs_weighted_by_window_is_averaging_them_end_to_end():
    """Three independent stretches of white noise of different lengths: the window-weighted
    pooled mean is the mean of the whole, its block error the whole's std / sqrt(n), and a
    consistent set of runs passes the chi-square check."""
    rng = np.random.default_rng(2)
    parts = [rng.normal(-1.4, 1.0, n) for n in (3000, 1000, 2000)]
    p = pool([x.mean() for x in parts], [x.std(ddof=1) / np.sqrt(x.size) for x in parts],
             [x.size for x in parts])
    whole = np.concatenate(parts)
    assert p.mean == pytest.approx(whole.mean(), rel=1e-12)
    assert p.sem_block == pytest.approx(1 / np.sqrt(whole.size), rel=0.05)
    assert p.chi2_p > 0.01 and p.sem == max(p.sem_block, p.sem_scatter)


def test_pooling_equal_runs_gives_the_ensemble_formulas_and_flags_a_scatter_too_large():
    means, sems = np.array([1.0, 1.2, 0.9, 1.3]), np.full(4, 0.01)
    p = pool(means, sems)
    assert p.mean == pytest.approx(means.mean())
    assert p.sem_block == pytest.approx(np.sqrt(np.sum(sems**2)) / 4)
    assert p.sem_scatter == pytest.approx(means.std(ddof=1) / 2)
    # the means scatter ~15x their claimed errors: the check says so, the error follows them
    assert p.chi2_p < 1e-6 and p.sem == p.sem_scatter
    one = pool([2.0], [0.1])
    assert (one.mean, one.sem) == (2.0, 0.1) and np.isnan(one.chi2_p)
    with pytest.raises(ValueError):
        pool([1.0, 2.0], [0.1], [1.0, 1.0])


@pytest.mark.parametrize("value, sem, verdict", [(1.01, 0.005, "within"),
                                                 (1.10, 0.005, "differs"),
                                                 (1.03, 0.02, "not resolved")])
def test_a_difference_is_claimed_within_a_tolerance_only_beyond_its_error(value, sem, verdict):
    out = compare_means(value, sem, 1.0, 0.0, 0.05)
    assert out["verdict"] == verdict
    assert out["relative_difference"] == pytest.approx(value - 1.0)
    if verdict == "not resolved":
        # with both windows k times longer the errors fall by sqrt(k): exactly resolved
        k = out["window_factor"]
        assert abs(value - 1.0) + 2 * out["relative_se"] / np.sqrt(k) == pytest.approx(0.05)
