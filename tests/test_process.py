"""`membrane_jax._process`: the guard against the per-process mapping limit."""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import pytest
from membrane_jax._process import mapping_count, release_if_crowded


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/maps is Linux's")
def test_compiled_programs_hold_mappings_until_released():
    before = mapping_count()
    assert before > 0
    kept = [jax.jit(lambda x, i=i: jnp.sin(x) * i + jnp.cumsum(x) ** 2) for i in range(20)]
    for i, f in enumerate(kept):
        f(jnp.ones(8 + i)).block_until_ready()
    grown = mapping_count()
    assert grown > before + 20  # every executable keeps mappings of its own
    assert not release_if_crowded(limit=10**9)  # below the limit: nothing dropped
    assert release_if_crowded(limit=0)
    assert mapping_count() < grown - 20
