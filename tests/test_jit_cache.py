"""The memory-map guard of long runs (`valvejax._jit_cache`)."""

import jax
import jax.numpy as jnp
import pytest

from valvejax import _jit_cache as jc


@pytest.mark.skipif(jc.map_count() is None or jc.max_map_count() is None, reason="needs Linux /proc")
def test_release_clears_compiled_executables_only_above_the_share():
    f = jax.jit(lambda x: jnp.sin(x) * 3.0)
    f(jnp.ones(4)).block_until_ready()
    assert f._cache_size() == 1
    assert not jc.release_if_needed(share=1.0)  # a process never holds all of the limit
    assert f._cache_size() == 1
    assert jc.release_if_needed(share=0.0)
    assert f._cache_size() == 0
    assert float(f(jnp.ones(4))[0]) == pytest.approx(3.0 * float(jnp.sin(1.0)))  # compiles again


def test_map_count_is_positive_where_proc_exists():
    n = jc.map_count()
    assert n is None or n > 10
