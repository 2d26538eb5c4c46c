"""The reward R = ζ - β d - η N (§4.2) and the travelled path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rfusion_jax.reward import episode_reward


@settings(max_examples=60, deadline=None)
@given(success=st.booleans(), travelled=st.floats(0, 5), n=st.integers(0, 13),
       zeta=st.floats(0, 10), beta=st.floats(0, 3), eta=st.floats(0, 1))
def test_episode_reward_is_paid_only_on_success(success, travelled, n, zeta, beta, eta):
    got = float(episode_reward(jnp.asarray(success), jnp.float32(travelled), jnp.int32(n),
                               zeta, beta, eta))
    expect = zeta - beta * travelled - eta * n if success else 0.0
    assert got == pytest.approx(expect, rel=1e-5, abs=1e-5)


def test_paper_weights_give_the_papers_scale():
    # 1.18 m and 4 vantage points (§9.2): 5 - 1.18 - 0.4.
    assert float(episode_reward(jnp.asarray(True), 1.18, 4)) == pytest.approx(3.42, abs=1e-5)


def test_episode_reward_never_nan_and_weights_can_be_traced():
    assert float(episode_reward(jnp.asarray(True), jnp.nan, 3)) == 0.0
    sweep = jax.vmap(lambda z, b: episode_reward(jnp.asarray(True), 1.0, 2, z, b, 0.1))(
        jnp.array([5.0, 6.0]), jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(sweep), [3.8, 3.8], rtol=1e-6)
