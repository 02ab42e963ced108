"""The honest end state of a fit (`_fit/status.py`): which evidence gives
`ok`, which `suspect` and with what reason, and the whiteness test."""

import numpy as np

from valvejax._fit import status as S

GOOD = dict(converged=True, finite=True, at_bound=[], noise_ratio=1.1, white=False, start_costs=[10.0],
            reproducible=(0.01, 1e-5), values={"Fc": 0.1, "Fs": 0.2})


def test_ok_needs_every_piece_of_evidence():
    assert S.classify(**GOOD)[0] == "ok"
    assert S.classify(**dict(GOOD, noise_ratio=5.0, white=True))[0] == "ok"  # a white residual suffices
    cases = {
        "bound": dict(at_bound=["Fc"]),
        "ill-conditioned": dict(reproducible=(0.9, 1e-4)),
        "ill-conditioned ": dict(reproducible=(0.1, 0.05)),
        "did not stop": dict(converged=False),
        "misses something": dict(noise_ratio=4.0),
        "Fs = ": dict(values={"Fc": 0.3, "Fs": 0.29}),
    }
    for word, change in cases.items():
        st, why = S.classify(**dict(GOOD, **change))
        assert st == "suspect" and word.strip() in why, (word, why)
    assert S.classify(**dict(GOOD, finite=False))[0] == "failed"


def test_local_minimum_against_model_misses_something():
    st, why = S.classify(**dict(GOOD, noise_ratio=4.0, start_costs=[10.0, 13.0, 10.2]))
    assert st == "suspect" and why.startswith("local minimum")
    st, why = S.classify(**dict(GOOD, noise_ratio=4.0, start_costs=[10.0, 10.3, 10.1]))
    assert st == "suspect" and why.startswith("model misses something") and "valvejax diagnose" in why


def test_whiteness_separates_white_from_correlated_noise():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(5000)
    assert S.whiteness(w)[0]
    ar = np.zeros_like(w)
    for k in range(1, len(w)):
        ar[k] = 0.7 * ar[k - 1] + w[k]
    white, share = S.whiteness(ar)
    assert not white and share > 0.1  # 0.7^k exceeds the 99 % bound up to lag 9 of 50


def test_advice_names_the_experiment():
    assert "without dither" in S.advice_for("Fc", dither=True, v_max=1e-3, vs=1e-4, base="x")
    assert "Stribeck" in S.advice_for("vs", dither=False, v_max=1e-4, vs=1e-3, base="x")
    assert S.advice_for("sigma1", dither=False, v_max=1e-2, vs=1e-4, base="base advice") == "base advice"
