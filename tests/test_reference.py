"""Accuracy against an independent SciPy DOP853 reference (tests/reference.py,
integrated piecewise between ramp corners, per-state atol).

Without dither the spool sticks and slips, and the reference's own error at
its default rtol 1e-10 is up to 6.4e-4 of the flow span at 2 kHz output
(8.6e-5 at 1 kHz; measured against rtol 1e-12): the no-dither tests use an
rtol-1e-12 reference. Measured (2026-12, this code): the default solve is
3.6e-6 (2 kHz) and 1.5e-5 (1 kHz) of the span from it; the README's 8.9e-5
(bench_simulate, against an rtol-1e-10 reference at 1 kHz) is the bound
asserted. With dither (no sticking) rtol 1e-10 suffices: 4.9e-6 at 2 kHz on
the short protocol (README: 5.0e-6 on the full one)."""

import numpy as np
import pytest

import valvejax as vj
from valvejax import _metrics as metrics
from valvejax._solve.methods import output_times

import reference as R

FS = 2000.0
TIGHT = dict(rtol=1e-12, atol=(1e-15, 1e-17, 1e-15, 1e-19))  # the reference of the no-dither tests
README_ERR = 8.9e-5  # README: forward, no dither, error / span of the default solve
DITHER_ERR = 1e-5  # README: 5.0e-6 (2 % 100 Hz), 6.6e-6 (2 % 300 Hz); measured 4.9e-6 (short, 2 % 100 Hz)
HYST_TOL = 2e-3  # % points of hysteresis (measured 5e-5 without, 1.1e-4 with dither)


def _compare(scale, dither, method="auto", fs=FS, **ref_kw):
    ts = output_times(15.0 * scale, fs)
    t, u, _, q_ref = R.reference(R.thesis_sim_knots(scale), ts, dither, **ref_kw)
    period = None if dither is None else 1.0 / dither[1]
    drive = vj.VoltageDrive(vj.thesis_sim(scale=scale), vj.SineDither(*map(float, dither)) if dither else None)
    sol = vj.simulate(vj.thesis(), drive, ts=ts, method=method)
    h_ref = float(metrics.hysteresis_pct(t, u, q_ref, period))
    h = float(metrics.hysteresis_pct(sol.ts, sol.u_cmd, sol.q, period))
    err = float(np.max(np.abs(np.asarray(sol.q) - q_ref)) / np.ptp(q_ref))
    return h, h_ref, err


@pytest.fixture(scope="module")
def tight_reference_1khz():
    """thesis-sim (15 s) without dither at 1 kHz, rtol 1e-12."""
    ts = output_times(15.0, 1000.0)
    return ts, R.reference(R.thesis_sim_knots(1.0), ts, **TIGHT)[3]


def test_full_thesis_sim_no_dither_matches_reference():
    # full 15 s protocol at 2 kHz: the adaptive solve and the reference are both cheap here
    h, h_ref, err = _compare(1.0, None, **TIGHT)
    assert abs(h - h_ref) < HYST_TOL
    assert err < README_ERR, err


def test_short_thesis_sim_with_dither_matches_reference():
    h, h_ref, err = _compare(0.2, (2.0, 100.0))
    assert abs(h - h_ref) < HYST_TOL
    assert err < DITHER_ERR, err


@pytest.mark.slow
@pytest.mark.parametrize("dither", [(2.0, 100.0), (5.0, 200.0), (2.0, 300.0)])
def test_full_thesis_sim_with_dither_matches_reference(dither):
    h, h_ref, err = _compare(1.0, dither)
    assert abs(h - h_ref) < HYST_TOL
    assert err < 2 * DITHER_ERR, err


def test_outputs_converge_as_tolerances_tighten(tight_reference_1khz):
    """Stick-slip event times are tolerance-sensitive. Before the step was
    bounded by `stable_dtmax`, 1e-5..1e-7 moved one slip of thesis-sim and
    changed the flow by ~9 % of its span. Now every tolerance from 1e-5 to
    1e-11 stays within 1e-3 of a 1e-12 reference (the README's claim;
    measured 3.1e-4, 8.8e-6, 2.3e-4, 2.6e-5 for 1e-5, 1e-7, 1e-9, 1e-11 at
    1 kHz), the default (1e-8) within the README's 8.9e-5 (measured 1.5e-5),
    and the loosest is the least accurate."""
    ts, q_ref = tight_reference_1khz
    drive = vj.VoltageDrive(vj.thesis_sim())
    errs = {}
    for tol in (1e-5, 1e-7, 1e-9, 1e-11, None):
        method = "auto" if tol is None else vj.Adaptive(rtol=tol, atol=tol)
        sol = vj.simulate(vj.thesis(), drive, ts=ts, method=method)
        errs[tol] = float(np.max(np.abs(np.asarray(sol.q) - q_ref)) / np.ptp(q_ref))
    assert all(e < 1e-3 for e in errs.values()), errs
    assert errs[None] < README_ERR, errs
    assert errs[1e-11] < 1e-4, errs
    assert errs[1e-5] > 3 * errs[1e-11], errs
    assert errs[1e-5] == max(errs.values()), errs
