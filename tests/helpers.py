"""Shared test helpers: valves, logs, finite differences, tree comparison and
the independent SciPy oracle (`reference.py`)."""

import os

import equinox as eqx
import jax
import numpy as np

import valvejax as vj

DATA = os.path.join(os.path.dirname(vj.__file__), "data")  # the shipped logs


def shipped_log(name="ramp_valve_A.csv"):
    """A log shipped in valvejax/data/, read with `vj.read_log`."""
    return vj.read_log(os.path.join(DATA, name))


def shipped_params(name="ramp_valve_A.csv"):
    """The parameters a shipped synthetic log was generated with, read from
    its `# valve: ... Fc=0.12, Fs=0.25, ...` metadata line (not hard-coded)."""
    import re

    meta = shipped_log(name).metadata()
    return {k: float(v) for k, v in re.findall(r"(\w+)=([-+0-9.eE]+)", meta["valve"])}


def thesis_valve(friction=None, output=None):
    """The thesis preset with its friction law and/or output map replaced."""
    vl = vj.thesis()
    if friction is not None:
        vl = eqx.tree_at(lambda a: a.friction, vl, friction)
    if output is not None:
        vl = eqx.tree_at(lambda a: a.output, vl, output)
    return vl


def central_difference(f, x, h):
    """Central differences of f (array -> array) at x, step h per coordinate
    (a scalar or one per coordinate): columns d f / d x_k."""
    x = np.asarray(x, dtype=float)
    h = np.broadcast_to(np.asarray(h, dtype=float), x.shape)
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e.flat[k] = h.flat[k]
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2.0 * h.flat[k]))
    return np.stack(cols, axis=-1)


def tree_allclose(a, b, rtol=1e-7, atol=0.0) -> bool:
    """True when two pytrees have the same structure and all leaves are close."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb))


def short_identification_case(reference, seed, duration=12.0, fs_max=2000.0):
    """`reference.random_identification_case(seed)` with its command's knots
    compressed in time to `duration` s (same shape, levels, dither, drive,
    noise, friction) and its sampling rate capped at `fs_max` Hz, so that a
    fit stays short in the default suite."""
    import dataclasses

    c = reference.random_identification_case(seed)
    f = float(duration) / float(c.knots[-1][0])
    return dataclasses.replace(c, knots=[(round(t * f, 9), u) for t, u in c.knots], fs=min(c.fs, float(fs_max)))


def reference_log(reference, case, path):
    """Write the reference's log of `case` as a CSV at `path` and read it with `vj.read_log`."""
    reference.write_csv(str(path), reference.make_log(case))
    return vj.read_log(str(path))
