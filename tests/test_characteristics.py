"""Natural frequency and cut-off from the JAX linearisation, checked against
analytic values and simulated sine responses."""

import numpy as np
import pytest

import valvejax as vj
from valvejax._optimise import characteristics as ch


@pytest.fixture(scope="module")
def chars():
    return ch.characteristics(vj.thesis())


def test_natural_frequencies_match_the_spring_mass_formulas(chars):
    # sliding: sqrt(k/m)/2pi = 32.8 Hz; sticking (LuGre bristles): sqrt((k+sigma0)/m)/2pi = 86 Hz
    assert chars["natural_frequency_hz"] == pytest.approx(np.sqrt(17000 / 0.4) / (2 * np.pi), rel=0.01)
    assert chars["natural_frequency_sticking_hz"] == pytest.approx(np.sqrt(117000 / 0.4) / (2 * np.pi), rel=0.01)
    assert chars["coil_corner_hz"] == pytest.approx(100 / (2 * np.pi * 0.1), rel=1e-6)
    # sliding: lightly damped (C + sigma2 + back-EMF ~ 4.4 N s/m -> zeta ~ 0.027); sticking ~ critically damped
    assert 0.01 < chars["damping_ratio_sliding"] < 0.05
    assert chars["damping_ratio_sticking"] > 0.7


def test_cutoff_against_simulated_sine(chars):
    """At the linearised -3 dB frequency the simulated sliding-regime valve has
    gain 1/sqrt(2) of its DC gain; the presliding (sticking) valve simulated
    with a tiny sine matches its linearisation."""
    vl = vj.thesis()
    fc = chars["cutoff_frequency_hz"]
    r = ch.sweep_check(vl, [1.0, fc], regime="sliding")
    sim = np.asarray(r["simulated_gain"])
    assert sim[1] / sim[0] == pytest.approx(1 / np.sqrt(2), rel=0.05)
    fcs = chars["cutoff_frequency_sticking_hz"]
    r = ch.sweep_check(vl, [5.0, fcs, 150.0], regime="sticking")
    assert np.allclose(r["simulated_gain"], r["linear_gain"], rtol=0.03)
    assert r["simulated_gain"][1] / r["simulated_gain"][0] == pytest.approx(1 / np.sqrt(2), rel=0.05)


def test_non_lugre_valve_has_no_sticking_linearisation():
    import equinox as eqx

    vl = eqx.tree_at(lambda v: v.friction, vj.thesis(), vj.Viscous(sigma2=0.2))
    c = ch.characteristics(vl)
    assert c["natural_frequency_sticking_hz"] is None
    assert c["natural_frequency_hz"] == pytest.approx(32.8, rel=0.01)
