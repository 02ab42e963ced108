"""Accuracy against an independent SciPy DOP853 reference (tests/reference.py,
rtol 1e-10, per-state atol, integrated piecewise between ramp corners)."""

import numpy as np
import pytest

import valvejax as vj
from valvejax import _metrics as metrics

import reference as R

FS = 2000.0


def _compare(scale, dither, method="auto"):
    ts = vj.solve.output_times(15.0 * scale, FS)
    t, u, _, q_ref = R.reference(R.thesis_sim_knots(scale), ts, dither)
    period = None if dither is None else 1.0 / dither[1]
    drive = vj.VoltageDrive(vj.thesis_sim(scale=scale), vj.SineDither(*map(float, dither)) if dither else None)
    sol = vj.simulate(vj.thesis(), drive, ts=ts, method=method)
    h_ref = float(metrics.hysteresis_pct(t, u, q_ref, period))
    h = float(metrics.hysteresis_pct(sol.ts, sol.u_cmd, sol.q, period))
    err = float(np.max(np.abs(np.asarray(sol.q) - q_ref)) / np.ptp(q_ref))
    return h, h_ref, err


def test_full_thesis_sim_no_dither_matches_reference():
    # full 15 s protocol: the adaptive solve and the reference are both cheap here
    h, h_ref, err = _compare(1.0, None)
    assert abs(h - h_ref) < 0.05
    assert err < 1e-3


def test_short_thesis_sim_with_dither_matches_reference():
    h, h_ref, err = _compare(0.2, (2.0, 100.0))
    assert abs(h - h_ref) < 0.05
    assert err < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("dither", [(2.0, 100.0), (5.0, 200.0), (2.0, 300.0)])
def test_full_thesis_sim_with_dither_matches_reference(dither):
    h, h_ref, err = _compare(1.0, dither)
    assert abs(h - h_ref) < 0.05
    assert err < 1e-3


def test_outputs_converge_as_tolerances_tighten():
    """Stick-slip event times are tolerance-sensitive. Before the step was
    bounded by `stable_dtmax`, 1e-5..1e-7 moved one slip of thesis-sim and
    changed the flow by ~9 % of its span. Now every tolerance from 1e-5 to
    1e-11 stays within 1e-3 of a 1e-12 reference, and the error falls as the
    tolerance tightens."""
    ts = vj.solve.output_times(15.0, 1000.0)
    _, _, _, q_ref = R.reference(R.thesis_sim_knots(1.0), ts, rtol=1e-12,
                                 atol=(1e-15, 1e-17, 1e-15, 1e-19))
    drive = vj.VoltageDrive(vj.thesis_sim())
    errs = {}
    for tol in (1e-5, 1e-7, 1e-9, 1e-11):
        sol = vj.simulate(vj.thesis(), drive, ts=ts, method=vj.Adaptive(rtol=tol, atol=tol))
        errs[tol] = float(np.max(np.abs(np.asarray(sol.q) - q_ref)) / np.ptp(q_ref))
    assert all(e < 1e-3 for e in errs.values()), errs
    assert errs[1e-11] < 1e-4, errs
    assert errs[1e-5] > 3 * errs[1e-11], errs
