"""The store of exported programs (`valvejax/_exported.py`): a stored program gives `eqx.filter_jit`'s results
bit for bit, a later process runs it without tracing the function, every static value and array shape is part
of the key, and the calls it cannot key exactly (or that `jax.export` refuses) go to `eqx.filter_jit`."""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax import _exported as X
from valvejax._diagnose import diagnose as D
from valvejax._fit import batch as _batch, lm as _lm, problem as _problem, starts as _starts, uncertainty as _unc
from valvejax._solve import simulate as _sim

import reference as R
from helpers import reference_log, shipped_log

TRACES = []


class Law(eqx.Module):
    gain: jnp.ndarray
    power: float = eqx.field(static=True)
    name: str = eqx.field(static=True)


def _law(law, x, y):
    TRACES.append(law.power)  # runs only while the function is traced
    out = law.gain * jnp.abs(x) ** law.power + jnp.sin(y)
    return out, law.name, {"sum": jnp.sum(out), "n": x.shape[0]}


law_exported = X.exported_jit(_law)


def _fresh(fn):
    """The same function in a new `ExportedJit`: nothing in memory, as in a fresh process."""
    return X.ExportedJit(fn=fn.fn, name=fn.name, jitted=eqx.filter_jit(fn.fn), programs=X._Programs())


@pytest.fixture
def store(tmp_path):
    X.use_store(str(tmp_path / "exported"))
    yield tmp_path / "exported"
    X.use_store(None)


def _entries(folder, suffix=X._SUFFIX):
    return sorted(f for f in os.listdir(folder) if f.endswith(suffix)) if os.path.isdir(folder) else []


def _same(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for u, v in zip(la, lb):
        if hasattr(u, "dtype"):
            assert u.dtype == v.dtype and np.array_equal(np.asarray(u), np.asarray(v))
        else:
            assert u == v


def test_a_stored_program_runs_without_tracing_and_equals_filter_jit(store):
    x = jnp.linspace(-1.0, 2.0, 7)
    y = jnp.arange(7.0)
    law = Law(gain=jnp.asarray(1.5), power=1.7, name="a")
    want = eqx.filter_jit(_law)(law, x, y)
    TRACES.clear()
    first = law_exported(law, x, y)  # exports (traces once) and stores
    assert TRACES == [1.7] and len(_entries(store)) == 1
    _same(first, want)
    again = _fresh(law_exported)(law, x, y)  # a fresh process: loads, does not trace
    assert TRACES == [1.7]
    _same(again, want)
    assert again[1] == "a" and again[2]["n"] == 7
    # new array values: the same program
    law2 = Law(gain=jnp.asarray(-0.5), power=1.7, name="a")
    want2 = eqx.filter_jit(_law)(law2, x + 1.0, y)
    n = len(TRACES)
    _same(_fresh(law_exported)(law2, x + 1.0, y), want2)
    assert len(TRACES) == n and len(_entries(store)) == 1


def test_every_static_value_and_shape_is_in_the_key(store):
    x, y = jnp.linspace(0.1, 1.0, 5), jnp.zeros(5)
    f = law_exported
    cases = [(Law(jnp.asarray(1.0), 2.0, "a"), x, y), (Law(jnp.asarray(1.0), 3.0, "a"), x, y),
             (Law(jnp.asarray(1.0), 2.0, "b"), x, y), (Law(jnp.asarray(1.0), 2.0, "a"), jnp.ones(6), jnp.ones(6)),
             (Law(jnp.asarray(1.0), 2.0, "a"), x.astype(jnp.float32), y.astype(jnp.float32))]
    for args in cases:
        _same(f(*args), eqx.filter_jit(_law)(*args))
    assert len(_entries(store)) == len(cases)
    for args in cases:  # each loads its own program
        _same(_fresh(f)(*args), eqx.filter_jit(_law)(*args))


def _with_fn(law, g, x):
    return law.gain * g(x)


class Fixed(eqx.Module):
    c: np.ndarray = eqx.field(static=True)


def _scaled(fixed, x):
    return fixed.c[0] * x


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")
def test_calls_it_cannot_key_exactly_go_to_filter_jit(store):
    f = X.exported_jit(_with_fn)
    law = Law(jnp.asarray(2.0), 1.0, "a")
    x = jnp.arange(3.0)
    assert np.array_equal(f(law, jnp.cos, x), 2.0 * jnp.cos(x))  # a function among the static values
    assert _entries(store) == []
    # under a trace: filter_jit, and the outer program is right
    out = jax.jit(lambda v: law_exported(law, v, v)[0])(x)
    assert np.array_equal(out, eqx.filter_jit(_law)(law, x, x)[0])
    assert _entries(store) == []
    with pytest.raises(ValueError, match="module-level"):
        X.exported_jit(lambda v: v)
    # an array in a static field prints with a few digits: never a key
    f2 = X.exported_jit(_scaled)
    for c in (0.1234567891, 0.1234567899):
        assert np.array_equal(f2(Fixed(np.array([c])), x), c * x)
    assert _entries(store) == []
    hash(law_exported)  # the wrapper stays hashable (as a static value itself)


def _checked(x):
    return eqx.error_if(x, x < 0, "negative input")


def test_a_program_export_refuses_runs_through_filter_jit(store):
    f = X.exported_jit(_checked)
    assert np.array_equal(f(jnp.arange(3.0)), jnp.arange(3.0))
    assert _entries(store) == [] and len(_entries(store, X._REFUSED)) == 1  # a host callback: refused
    with pytest.raises(Exception, match="negative input"):
        _fresh(f)(-jnp.ones(2))  # the error is still raised


def test_a_damaged_entry_is_exported_again(store):
    law = Law(jnp.asarray(1.0), 1.5, "a")
    x = jnp.linspace(0.0, 1.0, 4)
    law_exported(law, x, x)
    (entry,) = _entries(store)
    (store / entry).write_bytes(b"not a program")
    _same(_fresh(law_exported)(law, x, x), eqx.filter_jit(_law)(law, x, x))
    assert (store / entry).read_bytes() != b"not a program"


_FIT_PROGRAMS = (_batch._lm_batch, _batch._start_ok_batch, _starts.grid_costs_batch, _unc._drive_jvps,
                 _unc._drive_vjps, _lm._lm_solve, _sim.integrate, _problem.profiled_costs,
                 _problem.residual_and_jacobian_phys)


def _fit_two(logs):
    rs = vj.fit_many(vj.thesis(), logs, ("Fc", "Fs"), multistart=0, max_iter=4)
    return [(r.values, r.stderr, r.cost, r.status, r.status_reason, list(r.nrmse)) for r in rs]


@pytest.mark.slow
def test_a_batched_fit_through_the_store_equals_the_plain_one(store, tmp_path):
    """Two reference logs (not valvejax's data), a quick batched fit: without the store, exporting, and loading
    (every fit program emptied from memory, as in a fresh process) give the same results bit for bit."""
    logs = []
    for k in range(2):
        rng = np.random.default_rng([31, k])
        c = R.LogCase(seed=k, params=R.full_params(R.random_friction(rng)), knots=R.triangle_knots(4.0),
                      protocol="triangle", fs=250.0, noise_pct=0.5)
        logs.append(reference_log(R, c, tmp_path / f"log{k}.csv"))
    X.use_store(None)
    plain = _fit_two(logs)
    X.use_store(str(store))
    exported = _fit_two(logs)
    assert len(_entries(store)) >= 5
    for f in _FIT_PROGRAMS:
        f.programs.clear()
    loaded = _fit_two(logs)
    assert plain == exported == loaded


def test_the_diagnosis_programs_go_through_the_store(store):
    """The diagnosis's compiled functions (the score tests' effect outputs and their Jacobian, the refit's
    cost, the fit evaluation's outputs) are stored programs, not `eqx.filter_jit` lambdas that every process
    traces again, and their results through the store equal the plain ones."""
    lg = shipped_log()
    base = D.refit(vj.thesis(), [lg], ("Fc", "Fs"), max_iter=5)
    X.use_store(None)
    plain, _ = D.score_tests(base, [lg], ["flow_force", "stroke_force"])
    prob = D.refit_problem(vj.thesis(), [lg], ("Fc", "Fs"))
    c_plain = D._cost(prob, [0.0, 0.0, 0.0])
    X.use_store(str(store))
    stored, _ = D.score_tests(base, [lg], ["flow_force", "stroke_force"])
    assert [a.statistic for a in plain] == [b.statistic for b in stored]
    assert D._cost(prob, [0.0, 0.0, 0.0]) == c_plain
    D.evaluate_fit(vj.thesis(), [lg])
    for fn in (D._cost_jit, D._outputs_jit, D._eta_jac, D._eta_out, D._eta_out_many):
        assert isinstance(fn, X.ExportedJit) and fn.programs.by_key, fn
        assert all(v is not None for v in fn.programs.by_key.values()), fn.name
    assert len(_entries(store)) >= 5
