"""The simulated tracker's statistics: scatter matches the configured σ's, the mean error is the
held per-instance systematic (same across readings, different across seeds), measurement time
scales the noise, weather and outliers behave as documented.

Every test is seeded; the bounds are ~4.5σ of the test statistic, so a correct model fails with
probability < 1e-4 per check and a biased or mis-scaled one fails for sure.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from robcal.mocks.cell.world import Cell, polar_to_xyz, refractivity_ppm, xyz_to_polar

POINT = np.array([3000.0, 2000.0, -500.0])  # mm, tracker frame: a reflector on a stand ~3.6 m away


def _cell(seed: int, **tracker) -> Cell:
    cell = Cell.from_table({"seed": seed, "tracker": tracker})
    cell.set_static_reflector(POINT)
    assert cell.tracker.search()
    return cell


def _errors(cell: Cell, n: int, duration_s: float = 1.0):
    """Polar errors (Hz rad, V rad, d mm) of n readings against the true point, and the σ's."""
    hz0, v0, d0 = xyz_to_polar(POINT)
    out = np.empty((n, 3))
    for i in range(n):
        r = cell.tracker.measure(duration_s)
        assert r.status == "ok", r
        out[i] = (math.remainder(r.hz_rad - hz0, 2 * math.pi), r.v_rad - v0, r.distance_mm - d0)
    sr, sa, sh = cell.tracker.sigmas(d0, v0, duration_s)
    return out, np.array([sh, sa, sr])


def test_scatter_matches_sigma_and_mean_is_the_held_systematic() -> None:
    n = 3000
    cell = _cell(1)
    e, sig = _errors(cell, n)
    bias = np.array(cell.tracker.expected_bias(POINT))
    # the configured spec (AT500-class, σ = MPE/2) at d = 3.64 m
    d_m = np.linalg.norm(POINT) / 1000.0
    assert sig[2] == pytest.approx((5.0 + 0.15 * d_m) * 1e-3)
    assert sig[1] == pytest.approx((7.5 + 3.0 * d_m) * 1e-3 / (d_m * 1000.0))
    # the systematic is big enough to be seen: a test that would pass with zero bias is no test
    se = sig / math.sqrt(n)
    assert np.all(np.abs(bias) > 8 * se), (bias, se)
    # mean error = held systematic (zero-mean noise)
    z_mean = (e.mean(axis=0) - bias) / se
    assert np.all(np.abs(z_mean) < 4.5), z_mean
    # variance about the systematic matches σ² (chi-square with n dof, normal approximation)
    ratio = ((e - bias) ** 2).mean(axis=0) / sig**2
    assert np.all(np.abs(ratio - 1.0) < 4.5 * math.sqrt(2.0 / n)), ratio
    # held, not redrawn: both halves of the run share the same mean
    half = n // 2
    diff = (e[:half].mean(axis=0) - e[half:].mean(axis=0)) / (sig * math.sqrt(2.0 / half))
    assert np.all(np.abs(diff) < 4.5), diff
    # the three noise channels are independent
    c = np.corrcoef((e - bias).T)
    assert np.all(np.abs(c[np.triu_indices(3, 1)]) < 4.5 / math.sqrt(n))


def test_systematics_differ_across_seeds_and_are_held_per_cell() -> None:
    n = 800
    means = []
    for seed in (1, 3):
        cell = _cell(seed)
        e, sig = _errors(cell, n)
        means.append(e.mean(axis=0))
        se = sig / math.sqrt(n)
        assert np.all(np.abs(means[-1] - cell.tracker.expected_bias(POINT)) < 4.5 * se)
    s1 = Cell.from_table({"seed": 1}).truth.tracker_systematics
    s3 = Cell.from_table({"seed": 3}).truth.tracker_systematics
    assert s1 != s3
    # the means differ by far more than their standard error
    assert np.max(np.abs(means[0] - means[1]) / (sig * math.sqrt(2.0 / n))) > 10
    # systematics_scale = 0: no systematic at all
    cell = _cell(1, systematics_scale=0.0)
    e, sig = _errors(cell, n)
    assert np.all(np.abs(e.mean(axis=0)) < 4.5 * sig / math.sqrt(n))


def test_measurement_time_scales_noise_down_to_a_floor() -> None:
    cell = _cell(5, systematics_scale=0.0)
    d = float(np.linalg.norm(POINT))
    _, v, _ = xyz_to_polar(POINT)
    base = cell.tracker.sigmas(d, v, 1.0)
    assert cell.tracker.sigmas(d, v, 0.25)[0] == pytest.approx(2.0 * base[0])
    assert cell.tracker.sigmas(d, v, 2.0)[0] == pytest.approx(base[0] / math.sqrt(2.0))
    assert cell.tracker.sigmas(d, v, 100.0)[0] == pytest.approx(0.5 * base[0])  # the floor
    assert cell.tracker.sigmas(d, v, 0.0)[0] == pytest.approx(4.0 * base[0])  # single-shot cap
    n = 1500
    for duration, factor in ((0.25, 2.0), (4.0, 0.5)):
        e, sig = _errors(cell, n, duration)
        assert sig[2] == pytest.approx(factor * base[0])
        ratio = (e**2).mean(axis=0) / sig**2
        assert np.all(np.abs(ratio - 1.0) < 4.5 * math.sqrt(2.0 / n)), (duration, ratio)


def test_readings_are_consistent_polar_and_cartesian() -> None:
    cell = _cell(6, outlier_rate=0.2)
    for _ in range(200):
        r = cell.tracker.measure(0.5)
        np.testing.assert_allclose(r.xyz_mm, polar_to_xyz(r.hz_rad, r.v_rad, r.distance_mm), atol=1e-9)
        assert 0.0 <= r.hz_rad < 2 * math.pi and 0.0 < r.v_rad < math.pi


def test_weather_error_about_one_ppm_per_kelvin() -> None:
    # true air 25 °C, 1000 hPa; the instrument still set to 20 °C, 1013.25 hPa
    cell = _cell(7, systematics_scale=0.0, true_temp_c=25.0, true_pressure_hpa=1000.0)
    d = float(np.linalg.norm(POINT))
    ppm = cell.tracker.weather_ppm()
    assert ppm == pytest.approx(refractivity_ppm(cell.tracker.true_weather())
                                - refractivity_ppm(cell.tracker.environment))
    # the documented sensitivities: ≈ −0.95 ppm/°C, ≈ +0.27 ppm/hPa
    from robcal.mocks.cell.world import Weather
    d_t = refractivity_ppm(Weather(21.0)) - refractivity_ppm(Weather(20.0))
    d_p = refractivity_ppm(Weather(20.0, 1014.25)) - refractivity_ppm(Weather(20.0))
    assert -1.05 < d_t < -0.85 and 0.24 < d_p < 0.30
    assert ppm == pytest.approx(5 * d_t - 13.25 * d_p, rel=0.05)
    n = 400
    e, sig = _errors(cell, n)
    assert e[:, 2].mean() == pytest.approx(ppm * 1e-6 * d, abs=4.5 * sig[2] / math.sqrt(n))
    assert abs(ppm * 1e-6 * d) > 20 * sig[2] / math.sqrt(n)  # a visible effect (≈ 31 µm)
    # pushing the true weather removes it
    w = cell.tracker.true_weather()
    cell.tracker.set_environment(w.temp_c, w.pressure_hpa, w.humidity_pct)
    assert cell.tracker.weather_ppm() == pytest.approx(0.0, abs=1e-9)
    e, sig = _errors(cell, n)
    assert abs(e[:, 2].mean()) < 4.5 * sig[2] / math.sqrt(n)


def test_outliers_at_the_configured_rate_and_flagged() -> None:
    n, rate = 3000, 0.03
    cell = _cell(8, systematics_scale=0.0, outlier_rate=rate, outlier_mm=0.1)
    flags, errs = [], []
    for _ in range(n):
        r = cell.tracker.measure(1.0)
        flags.append(r.outlier)
        errs.append(float(np.linalg.norm(r.xyz_mm - POINT)))
    flags_a, errs_a = np.array(flags), np.array(errs)
    k = int(flags_a.sum())
    assert abs(k - rate * n) < 4.5 * math.sqrt(n * rate * (1 - rate)), k
    assert errs_a[flags_a].min() > 0.05  # gross: at least outlier_mm minus the noise
    assert errs_a[~flags_a].max() < 0.08  # the rest within the normal scatter (σ ≈ 10 µm)


def test_warm_up_not_ready_then_noisier_then_settled() -> None:
    cell = Cell.from_table({"seed": 9, "tracker": {"warm_up_s": 60.0, "settle_tau_s": 30.0,
                                                   "warm_noise_factor": 3.0}})
    assert not cell.tracker.warmed_up()
    r = cell.tracker.measure(1.0)
    assert r.status == "not_ready" and math.isnan(r.distance_mm)
    cell.clock.advance(60.0)
    assert cell.tracker.warmed_up()
    r1 = cell.tracker.measure(1.0)
    assert r1.status == "ok"
    cell.clock.advance(600.0)
    r2 = cell.tracker.measure(1.0)
    assert r1.sigma_range_mm / r2.sigma_range_mm == pytest.approx(3.0, rel=0.02)


def test_wrong_reflector_type_biases_the_distance_by_the_constant_difference() -> None:
    cell = _cell(10, systematics_scale=0.0)
    cell.tracker.set_reflector("TBR0.5")  # the beam still hits the 1.5" RRR of [mock.truth]
    n = 200
    e, sig = _errors(cell, n)
    assert e[:, 2].mean() == pytest.approx(-5.3, abs=4.5 * sig[2] / math.sqrt(n))
    with pytest.raises(ValueError, match="unknown reflector"):
        cell.tracker.set_reflector("RRR2")
