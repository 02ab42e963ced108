"""Synthetic logs simulated from known parameters (for demos and the
shipped data; the tests draw their data from the independent
tests/reference.py instead)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.signal import lfilter

from .._drives import CurrentDrive, SineDither, VoltageDrive
from .._model.effects import AbstractEffect
from .._model.library import typical_effect
from .._model.params import set_params, thesis
from .._model.valve import Valve
from .._signals import AbstractSignal, Sampled, thesis_exp
from .._solve.methods import STEP_POLICY, AbstractMethod, FixedStep, output_times
from .._solve.simulate import simulate
from .log import Log, log_from_arrays

def synthetic_log(valve: Valve, cmd: AbstractSignal, *, fs: float = 1000.0, current: bool = True,
                  noise_i_A: float = 1e-4, noise_y: float = 0.03, offset_y: float = 0.0,
                  dither: SineDither | None = None, seed: int = 0, path: str = "<synthetic>",
                  meta: tuple[str, ...] = (), method: AbstractMethod | None = None) -> Log:
    """A ramp log simulated from known parameters, with measurement noise.

    current=True: a current-controlled amplifier, the coil current follows
    (cmd(t) + dither(t)) / R exactly and is logged with Gaussian noise of std
    `noise_i_A` (A); current=False: a voltage amplifier (coil equation), no
    current column. The output gets Gaussian noise of std `noise_y` (its unit)
    and a sensor offset `offset_y`. `dither` is a `SineDither` or None. Put a
    `sensor_lag` effect on `valve` to model a filtering sensor.

    **Arguments:**

    - `valve`: the true model.
    - `cmd`: the command voltage signal (V), e.g. `thesis_exp()`.
    - `fs`: the sampling rate (Hz), default 1000.
    - `current`: a current-controlled amplifier with a logged current (default True).
    - `noise_i_A`: the current's noise std (A), default 1e-4.
    - `noise_y`: the output's noise std (output unit), default 0.03.
    - `offset_y`: the output's sensor offset (output unit), default 0.
    - `dither`: a `SineDither`, or None (default).
    - `seed`: the noise's random seed.
    - `path`, `meta`: the log's name and `#` metadata lines.
    - `method`: the solver (default `STEP_POLICY.for_synthetic`).

    **Returns:** the `Log`.
    """
    ts = output_times(cmd.t1, fs)
    if current:
        # a fine grid keeps the prescribed current (ramp + dither) exact to < 1e-6 A
        tf = output_times(cmd.t1, max(20.0 * fs, 20_000.0 if dither is not None else fs))
        uf = np.asarray(jax_map(cmd, tf))
        if dither is not None:
            uf = uf + np.asarray(jax_map(dither, tf))
        drive = CurrentDrive(Sampled(tf, uf / float(valve.R)), cmd)
    else:
        drive = VoltageDrive(cmd, dither)
    if method is None:
        method = STEP_POLICY.for_synthetic(None if dither is None else float(dither.frequency_hz))
    sol = simulate(valve, drive, ts=ts, method=method)
    rng = np.random.default_rng(seed)
    y = np.asarray(sol.q) + offset_y + rng.normal(0.0, noise_y, ts.shape)
    # current mode: the logged u is the command; voltage mode: the voltage applied (with its dither)
    u = np.asarray(sol.u_cmd) if current else np.asarray(sol.u)
    i = np.asarray(sol.i) + rng.normal(0.0, noise_i_A, ts.shape) if current else None
    return log_from_arrays(ts, u, y, i=i, output=valve.output.name, path=path, meta=meta)


def jax_map(sig, ts):
    """Evaluate a signal at many times (vmap)."""
    return jax.vmap(sig)(jnp.asarray(ts))


def hidden_effect_log(effect: AbstractEffect | str | None = None, *, valve: Valve | None = None,
                      cmd: AbstractSignal | None = None, fs: float = 500.0, noise_pct: float = 0.5,
                      filter_hz: float | None = 50.0, offset: float = 0.0, friction: dict[str, float] | None = None,
                      seed: int = 0, path: str = "<hidden>", method: AbstractMethod = FixedStep(5e-5)) -> Log:
    """A voltage-driven ramp log from a valve with a hidden `effect` (an
    effect instance, a name at its typical strength, or None), with noise.

    The truth: `valve` (default: the thesis preset) with optional parameter
    overrides `friction` (a dict), simulated by RK4 at 5e-5 s (finer than
    diagnosis's 1e-4 s). Measurement: Gaussian
    noise of std `noise_pct` % of the output span, then a first-order
    low-pass at `filter_hz` (the sensor's electronics; the noise std after
    the filter is `noise_pct`), and an `offset`.

    **Arguments:**

    - `effect`: the hidden effect: an `AbstractEffect`, a registered name
      (`EFFECTS`) at its typical strength, or None (default).
    - `valve`: the true model without the effect (default `thesis()`).
    - `cmd`: the command voltage signal (V), default `thesis_exp(scale=0.2)`.
    - `fs`: the sampling rate (Hz), default 500.
    - `noise_pct`: the output noise std, % of the output span, default 0.5.
    - `filter_hz`: the sensor's first-order low-pass (Hz), default 50; None: white noise.
    - `offset`: the sensor offset (output unit), default 0.
    - `friction`: flat parameter overrides of `valve` (e.g. `{"Fc": 0.08}`), or None.
    - `seed`: the noise's random seed.
    - `path`: the log's name.
    - `method`: the solver (default RK4 at 5e-5 s).

    **Returns:** the voltage-driven `Log` (no current column).
    """

    vl = thesis() if valve is None else valve
    if friction:
        vl = set_params(vl, friction)
    if isinstance(effect, str):
        effect = typical_effect(effect)
    if effect is not None:
        vl = vl.with_effect(effect)
    cmd = thesis_exp(scale=0.2) if cmd is None else cmd
    ts = output_times(cmd.t1, fs)
    sol = simulate(vl, VoltageDrive(cmd), ts=ts, method=method)
    q = np.asarray(sol.q)
    rng = np.random.default_rng(seed)
    span = float(q.max() - q.min())
    w = rng.normal(0.0, 1.0, ts.shape)
    if filter_hz:
        c = math.exp(-2 * math.pi * filter_hz / fs)
        w = lfilter([1 - c], [1, -c], w)
        w = w / math.sqrt((1 - c) ** 2 / (1 - c * c))
    y = q + offset + noise_pct / 100.0 * span * w
    meta = (f"# hidden effect: {effect.name if effect is not None else 'none'}",
            f"# noise: {noise_pct} % of span, first-order filter {filter_hz} Hz, seed {seed}",
            f"# clean span: {span:.12g}")
    return log_from_arrays(ts, np.asarray(sol.u_cmd), y, output=vl.output.name, path=path, meta=meta)


def hidden_noise_floor(log, noise_pct: float) -> float:
    """The NRMSE a perfect model would reach on a `hidden_effect_log` made
    with `noise_pct`: the noise std (`noise_pct` % of the clean output's
    peak-to-peak, recorded as the log's `clean span` metadata) over the
    measured output's std. A log without that line (written before it was
    recorded) falls back to the noisy peak-to-peak, which overstates the
    floor by the noise's share of the extremes (3-6 % at 0.5 % noise)."""
    y = np.asarray(log.y)
    md = log.metadata()
    span = float(md["clean span"]) if "clean span" in md else float(np.ptp(y))
    return noise_pct / 100.0 * span / float(np.std(y))
