"""compare(): fit %, loop metrics, whiteness tests with 99 % bounds, regimes,
spectrum, and the residual signature."""

import os

import numpy as np
import pytest

import valvejax as vj
from valvejax._diagnose import compare as C
from valvejax._diagnose.statistics import ar_fit

DATA = os.path.join(os.path.dirname(vj.__file__), "data")


@pytest.fixture(scope="module")
def none_log():
    return vj.read_log(os.path.join(DATA, "hidden_none.csv"))


@pytest.fixture(scope="module")
def overlap_log():
    return vj.read_log(os.path.join(DATA, "hidden_overlap.csv"))


def test_compare_true_model_is_near_the_noise_floor(none_log):
    c = C.compare(vj.thesis(), none_log)
    r = c["logs"][0]
    assert r["fit_pct"] > 98.0  # noise 0.5 % of span
    assert abs(r["measured"]["hysteresis_pct"] - r["model"]["hysteresis_pct"]) < 1.0
    assert r["autocorrelation"]["bound99"] == pytest.approx(2.5758 / np.sqrt(none_log.n), rel=1e-3)
    for k in ("sticking", "sliding", "rising", "falling", "hold", "position 1/4", "command level 4/4"):
        assert k in r["regimes"], k
    assert set(c["residual_signature"]["r2"]) == {"time", "position", "velocity sign", "current level", "frequency"}
    assert "arrays" not in c.to_dict() and len(c.arrays) == 1


def test_compare_shows_the_misfit_of_a_missing_overlap(none_log, overlap_log):
    c0 = C.compare(vj.thesis(), none_log)["logs"][0]
    c1 = C.compare(vj.thesis(), overlap_log)
    r1 = c1["logs"][0]
    assert r1["fit_pct"] < c0["fit_pct"] - 3.0
    assert r1["autocorrelation"]["white"] is False
    # the dead band lives at low positions: the residual there is the largest
    pos = {k: v["rms"] for k, v in r1["regimes"].items() if k.startswith("position")}
    assert max(pos, key=pos.get) in ("position 1/4", "position 2/4")


def test_whiteness_bounds_on_white_noise():
    rng = np.random.default_rng(0)
    e = rng.normal(size=4000)
    lags, ac, b = C.autocorrelation(e)
    assert ac[0] == pytest.approx(1.0)
    assert np.mean(np.abs(ac[1:]) > b) < 0.06
    _, xc = C._xcorr(rng.normal(size=4000), e, 50)
    assert np.mean(np.abs(xc) > b) < 0.06


def test_ar_fit_recovers_an_ar1():
    rng = np.random.default_rng(1)
    w = rng.normal(size=5000)
    x = np.zeros_like(w)
    for k in range(1, len(w)):
        x[k] = 0.6 * x[k - 1] + w[k]
    a, s2 = ar_fit(x)
    assert len(a) >= 1 and a[0] == pytest.approx(0.6, abs=0.05)
    assert s2 == pytest.approx(1.0, rel=0.1)


def test_signature_names_position_and_frequency():
    class F:
        pass

    t = np.linspace(0, 10, 5001)
    x = 3 * (t / 10) ** 2  # a position moving non-uniformly in time
    r_pos = np.sin(2 * np.pi * x / 1.5)  # a function of position
    assert C._r2_groups(r_pos, C._bins(x, 10)[0]) > 0.8
    assert C._r2_poly(r_pos, t) < 0.5
    f, share = C._peak_share(np.sin(2 * np.pi * 7.0 * t) + 0.1 * np.random.default_rng(2).normal(size=t.size), 500)
    assert f == pytest.approx(7.0, abs=0.6) and share > 0.8
