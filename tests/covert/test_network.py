"""The ground ad-hoc network (Section II-B): SNR, link sets, M̄ links, rate at the allocated power."""
from __future__ import annotations

import numpy as np
import pytest

from covert.network import (NetworkConfig, connected_fraction, effective_distance_m, links, nominal_power_w,
                            rate_bps, required_link_m, snr)


def test_snr_by_hand():
    cfg = NetworkConfig(eta_ground=3.0, bandwidth_hz=1e6, n0_dbm_hz=-174.0)
    n0b = 10 ** (-17.4) * 1e-3 * 1e6  # -174 dBm/Hz over 1 MHz, in W
    assert cfg.noise_w == pytest.approx(n0b)
    assert snr(1e-4, 100.0, cfg) == pytest.approx(1e-4 * 100.0 ** -3 / n0b)


def test_links_required_neighbour_and_nominal_power():
    nodes = np.array([[0, 0, 0], [10, 0, 0], [30, 0, 0], [70, 0, 0.0]])
    cfg = NetworkConfig(min_links=2)
    np.testing.assert_allclose(required_link_m(nodes, cfg), [30, 20, 30, 60])
    d = effective_distance_m(nodes, cfg)
    assert np.all(np.isinf(np.diag(d))) and np.allclose(d, d.T)
    p_nom = nominal_power_w(nodes, cfg)
    m = links(p_nom, nodes, cfg)
    assert np.all(m.sum(axis=1) >= 2)  # the nominal power gives exactly M̄ links (ties aside)
    np.testing.assert_array_equal(m[0], [False, True, True, False])
    assert not np.any(links(0.5 * p_nom, nodes, cfg).sum(axis=1) >= 2)
    # detour lengthens effective distances, so more power is needed
    assert np.all(nominal_power_w(nodes, NetworkConfig(detour=1.5)) > p_nom)


def test_rate_grows_with_power_and_drops_to_zero_below_threshold(rng):
    nodes = np.c_[rng.uniform(0, 500, (25, 2)), np.zeros(25)]
    cfg = NetworkConfig()
    p = np.geomspace(1e-9, 20, 40)[None, :].repeat(25, 0)  # (N, H)
    r = rate_bps(p, nodes, cfg)
    assert np.all(np.diff(r, axis=1) >= 0)
    p_nom = nominal_power_w(nodes, cfg)[:, None]
    assert np.all(r[p < p_nom] == 0) and np.all(r[p >= p_nom] > 0)
    frac = connected_fraction(p, nodes, cfg)
    assert frac[0] == 0 and frac[-1] == 1
    # Shannon at a known SNR: γ = 3 -> 2 bit/s/Hz
    d = required_link_m(nodes, cfg)[0]
    p3 = 3 * cfg.noise_w * d ** cfg.eta_ground
    assert rate_bps(np.full((25, 1), p3), nodes, cfg)[0, 0] == pytest.approx(2 * cfg.bandwidth_hz)


def test_price_of_covertness_shows_in_rate(rng):
    """Descaling a 100 µW covert power to 30% costs a visible share of the rate."""
    nodes = np.c_[rng.uniform(0, 500, (25, 2)), np.zeros(25)]
    r_full = rate_bps(np.full((25, 1), 1e-4), nodes).mean()
    r_03 = rate_bps(np.full((25, 1), 0.3e-4), nodes).mean()
    assert r_03 < 0.9 * r_full


def test_bad_config_refused():
    with pytest.raises(ValueError, match="min_links"):
        NetworkConfig(min_links=0)
    with pytest.raises(ValueError, match="detour"):
        NetworkConfig(detour=0.5)
    with pytest.raises(ValueError, match="bandwidth"):
        NetworkConfig(bandwidth_hz=-1)
    with pytest.raises(ValueError, match="cannot give"):
        required_link_m(np.zeros((2, 3)), NetworkConfig(min_links=2))
    with pytest.raises(ValueError, match="NaN"):
        effective_distance_m(np.full((3, 3), np.nan))
