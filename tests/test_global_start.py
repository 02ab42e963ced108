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
    lv = g.levels(NAMES)
    assert len(lv) == g.n_vs * g.n_sigma0
    vss, s0s = sorted({a for a, _ in lv}), sorted({b for _, b in lv})
    assert vss[0] == pytest.approx(1e-5) and vss[-1] == pytest.approx(1e-3)
    assert s0s[0] == pytest.approx(1e4) and s0s[-1] == pytest.approx(1e6)
    assert np.all(np.diff(np.log(vss)) < np.log(2.2))  # levels about a factor 2 apart (the basin's width)
    assert g.levels(("Fc", "Fs", "vs")) == [(a, None) for a in vss]  # sigma0 not fitted: its level is the valve's
    # the geometry's (Fc, Fs) clipped to the range, and the line scan around it
    assert g.geometry(1.0, 5.0) == pytest.approx((0.5, 1.5))
    assert g.geometry(0.1, 0.101) == pytest.approx((0.1, 0.105))
    d = g.line(0.1, 0.15)
    assert d[0] == pytest.approx(0.025) and d[-1] == pytest.approx(0.1) and len(d) == g.d_factors[2]


def test_the_grid_in_two_passes():
    """`GlobalRange.passes` and `starts._two_pass` on a rough synthetic grid (levels x line, as the real
    one: a level's floor plus line costs that jump by 2-4x between neighbours)."""
    rng = np.random.default_rng(5)
    g = _fstarts.GlobalRange()
    n_levels, n_line = g.n_vs * g.n_sigma0, g.d_factors[2]
    grid = (1.0 + rng.uniform(0, 3, n_levels))[:, None] * rng.uniform(1, 4, (n_levels, n_line))
    grid[7, 10] = np.nan  # a failed simulation
    calls = []

    def costs_of(rows):
        calls.append([r.copy() for r in rows])
        return [grid.ravel()[r] for r in rows]

    out = _fstarts._two_pass(g, n_levels, n_line, costs_of)[0].reshape(n_levels, n_line)
    first, second = calls[0][0], calls[1][0]
    assert len(calls) == 2 and np.array_equal(first, g.passes(n_levels, n_line))
    assert np.array_equal(np.unique(first % n_line), np.arange(0, n_line, g.coarse_stride))  # every 2nd point
    assert np.intersect1d(first, second).size == 0
    coarse = grid[:, ::g.coarse_stride]
    fine = np.argsort(np.min(np.where(np.isfinite(coarse), coarse, np.inf), axis=1), kind="stable")[:g.n_fine]
    assert set(second // n_line) == set(fine)  # the rest of the n_fine best levels' lines
    done = np.zeros((n_levels, n_line), bool)
    done[:, ::g.coarse_stride] = True
    done[fine] = True
    assert np.array_equal(out[done], grid[done], equal_nan=True) and np.all(np.isinf(out[~done]))
    # the levels that rank best on the whole grid are among those completed, so they rank the same
    full_rank = np.argsort(np.nanmin(grid, axis=1), kind="stable")
    two_rank = np.argsort(np.min(np.where(np.isfinite(out), out, np.inf), axis=1), kind="stable")
    k = next(j for j in range(n_levels) if full_rank[j] not in fine)  # the first level the second pass left out
    assert k >= g.n_starts and np.array_equal(two_rank[:k], full_rank[:k])
    # two logs at once: each log's second pass its own levels
    calls.clear()
    two = _fstarts._two_pass(g, n_levels, n_line, lambda rows: [grid.ravel()[r] * (1 + m) for m, r in enumerate(rows)],
                             n_logs=2)
    assert np.array_equal(two[1][np.isfinite(two[1])], 2 * two[0][np.isfinite(two[0])])
    # one pass (coarse_stride 1): the whole grid, no second pass
    calls.clear()
    whole = _fstarts._two_pass(_fstarts.GlobalRange(coarse_stride=1), n_levels, n_line, costs_of)[0]
    assert len(calls) == 1 and np.array_equal(whole, grid.ravel(), equal_nan=True)


def test_global_phase_applies_only_where_it_can_rank():
    lg, dithered = vj.shipped_log("ramp_valve_A.csv"), vj.shipped_log("ramp_valve_A_dither.csv")
    assert lg.dither_hz is None and dithered.dither_hz is not None
    assert _fstarts.searches_globally(NAMES, _fstarts.DEFAULT_RANGE, [lg])
    assert not _fstarts.searches_globally(("Fc", "Fs"), _fstarts.DEFAULT_RANGE, [lg])  # nothing to grid
    assert not _fstarts.searches_globally(NAMES, None, [lg])
    assert not _fstarts.searches_globally(NAMES, _fstarts.DEFAULT_RANGE, [lg, dithered])  # (see its docstring)


@pytest.mark.slow  # (a documented limit; the default suite's reference-log fits: test_identify_reference.py)
@pytest.mark.xfail(strict=True, reason="issue 12 open: from the preset, with vs and sigma0 fitted too, the global "
                   "phase misses (2026-12-21, the vs x sigma0 grid: seed 6 `ok` at 0.994x the floor with sigma0 12 % "
                   "off yet reported determined, while the fit from the truth ends at 1.21x: the data favour the "
                   "wrong minimum; seed 16 Fc 23 % off, suspect: a local minimum)")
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
