"""The global start phase (issue 12, point 1): fits from the thesis preset of
logs from the independent reference simulator whose friction is far from
the preset's (Fc 0.1 N)."""

import dataclasses

import numpy as np
import pytest

import valvejax as vj
from valvejax._fit import starts as _fstarts

R = pytest.importorskip("reference")

NAMES = ("Fc", "Fs", "vs", "sigma0")


def _short_case(seed):
    """The random case of `seed` with a short, clean protocol (12 s thesis-exp at 1 kHz, current
    drive, no dither), so that a fit takes well under a minute."""
    c = R.random_identification_case(seed)
    return dataclasses.replace(c, knots=R.thesis_exp_knots(12.0, 12.0), protocol="thesis_exp", fs=1000.0,
                               dither=None, drive="current", log_current=True, current_noise_A=2e-5,
                               noise_pct=0.5, noise_filter_hz=None)


def test_global_range_default_and_grid():
    g = _fstarts.GlobalRange()
    assert g.Fc == (0.02, 0.5) and g.Fs_over_Fc == (1.05, 3.0) and g.vs == (1e-5, 1e-3) and g.sigma0 == (1e4, 1e6)
    pts = g.grid([0.3])
    assert pts.shape == ((g.n_Fc + 1) * g.n_ratio * g.n_vs * g.n_sigma0, 4)
    assert pts[:, 0].min() == pytest.approx(0.02) and pts[:, 0].max() == pytest.approx(0.5)
    assert np.all(pts[:, 1] / pts[:, 0] >= 1.05 - 1e-12) and np.all(pts[:, 1] / pts[:, 0] <= 3 + 1e-12)
    assert set(np.round(pts[:, 2], 12)) == {1e-5, 1e-4, 1e-3}


@pytest.mark.slow  # (a documented limit; the default suite's reference-log fits: test_identify_reference.py)
@pytest.mark.xfail(strict=True, reason="issue 12 open: from the preset, with vs and sigma0 fitted too, the global "
                   "phase misses (seed 6: Fs 56 % off yet reported determined; seed 16: Fc 28 % off)")
@pytest.mark.parametrize("seed", [6, 16])
def test_fit_from_preset_finds_friction_far_from_it(seed, tmp_path):
    case = _short_case(seed)
    truth = {k: float(case.params[k]) for k in NAMES}
    assert truth["Fc"] >= 0.2 or truth["Fc"] <= 0.05  # far from the preset's 0.1 N
    path = str(tmp_path / f"id_{seed}.csv")
    R.write_csv(path, R.make_log(case))
    lg = vj.read_log(path)
    # everything from the preset: Fc, Fs, vs, sigma0 fitted, sigma1, sigma2 fixed at the thesis values
    res = vj.fit(vj.thesis(), lg, NAMES, search=_fstarts.DEFAULT_RANGE)
    assert res.initial["Fc"] != truth["Fc"]
    assert abs(res.values["Fc"] / truth["Fc"] - 1) <= 0.10, (res.values, truth)
    # the others where the fit says the log determines them, and never `ok` while far off
    for k in NAMES[1:]:
        assert abs(res.values[k] / truth[k] - 1) <= 0.10 or not res.identifiable[k], (k, res.values, truth)
