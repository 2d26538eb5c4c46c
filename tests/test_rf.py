"""Ranging model against float64 numpy references and its statistics."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rfusion_jax.config import RFConfig
from rfusion_jax.rf import polarization_coupling, round_trip_distance, sample_range, snr_db

PARAMS = RFConfig()
coord = st.floats(-1.0, 1.0, allow_nan=False, width=32)
vec3 = st.tuples(coord, coord, coord).map(np.array)


def unit(v):
    return v / np.linalg.norm(v)


def coupling_reference(p, antenna, tag_axis, antenna_axis):
    """sin²θ (dipole pattern) · cos²ψ (polarization mismatch), from angles, in float64."""
    los = unit(p - antenna)
    t, a = unit(tag_axis), unit(antenna_axis)
    sin2_theta = 1.0 - np.dot(t, los) ** 2
    t_proj, a_proj = t - np.dot(t, los) * los, a - np.dot(a, los) * los
    if np.linalg.norm(t_proj) < 1e-9:
        return 0.0
    cos_psi = np.dot(unit(t_proj), unit(a_proj))
    return sin2_theta * cos_psi**2


@settings(max_examples=60, deadline=None)
@given(vec3, vec3, vec3)
def test_round_trip_matches_float64(p, tx, rx):
    expect = np.linalg.norm(p - tx) + np.linalg.norm(p - rx)
    got = round_trip_distance(jnp.asarray(p, jnp.float32), jnp.asarray(tx, jnp.float32),
                              jnp.asarray(rx, jnp.float32))
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(float(got), expect, rtol=1e-5, atol=1e-5)


def test_round_trip_is_eq1_when_foci_coincide():
    p, ant = jnp.array([0.1, 0.2, 0.0]), jnp.array([0.0, 0.0, 0.4])
    assert float(round_trip_distance(p, ant, ant)) == pytest.approx(
        2 * float(jnp.linalg.norm(p - ant)), rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(vec3, vec3, vec3, vec3)
def test_polarization_coupling_matches_angle_reference(p, antenna, tag_axis, antenna_axis):
    assume(np.linalg.norm(p - antenna) >= 0.05 and np.linalg.norm(tag_axis) >= 0.05
           and np.linalg.norm(antenna_axis) >= 0.05)
    los = unit(p - antenna)
    assume(abs(np.dot(unit(antenna_axis), los)) <= 0.99)  # not along the line of sight
    expect = coupling_reference(p, antenna, tag_axis, antenna_axis)
    got = polarization_coupling(*(jnp.asarray(x, jnp.float32)
                                  for x in (p, antenna, tag_axis, antenna_axis)))
    assert float(got) == pytest.approx(expect, abs=1e-4)


def test_snr_falls_with_distance_and_with_mismatch():
    tx, rx = jnp.array([0.04, 0.0, 0.4]), jnp.array([-0.04, 0.0, 0.4])
    x = jnp.array([1.0, 0.0, 0.0])
    near, far = jnp.array([0.0, 0.0, 0.2]), jnp.array([0.0, 0.0, -0.4])
    assert snr_db(far, tx, rx, x, x, PARAMS) < snr_db(near, tx, rx, x, x, PARAMS)
    angles = np.deg2rad([0, 30, 60, 90])
    snrs = [float(snr_db(near, tx, rx, jnp.array([np.cos(a), np.sin(a), 0.0]), x, PARAMS))
            for a in angles]
    assert all(a > b for a, b in zip(snrs, snrs[1:]))
    # Two-way loss of a co-located pair: 20 log10(cos²ψ) below the co-polarized reading.
    assert snrs[1] - snrs[0] == pytest.approx(20 * np.log10(np.cos(angles[1]) ** 2), abs=0.2)
    cross = sample_range(jax.random.PRNGKey(0), near, tx, rx, jnp.array([0.0, 1.0, 0.0]), x,
                         PARAMS)
    assert not bool(cross.valid) and float(cross.round_trip) == 0.0


def _many_readings(params, n=20000, seed=0):
    p = jnp.array([0.1, -0.1, 0.1])
    tx, rx = jnp.array([0.04, 0.0, 0.4]), jnp.array([-0.04, 0.0, 0.4])
    x = jnp.array([1.0, 0.0, 0.0])
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    r = jax.vmap(lambda k: sample_range(k, p, tx, rx, x, x, params))(keys)
    return np.asarray(r.round_trip) - float(round_trip_distance(p, tx, rx)), r


def test_ninety_percent_of_errors_fall_within_delta():
    err, r = _many_readings(RFConfig(outlier_rate=0.0))
    assert bool(jnp.all(r.valid))
    frac = np.mean(np.abs(err) <= PARAMS.delta)
    assert frac == pytest.approx(0.90, abs=0.01)  # 20000 samples: σ of the fraction is 0.002
    assert np.std(err) == pytest.approx(PARAMS.sigma, rel=0.03)


def test_outliers_occur_at_the_configured_rate_and_only_lengthen_the_path():
    params = RFConfig(outlier_rate=0.2, outlier_max=0.5)
    err, _ = _many_readings(params)
    clean, _ = _many_readings(RFConfig(outlier_rate=0.0))
    # Beyond 6σ the Gaussian contributes nothing; uniform outliers land there with
    # probability 0.2 * (0.5 - 6σ) / 0.5.
    far = 6 * params.sigma
    assert np.mean(err > far) == pytest.approx(0.2 * (0.5 - far) / 0.5, abs=0.01)
    assert np.mean(err < -far) == 0.0 and np.mean(np.abs(clean) > far) == 0.0


def test_non_finite_input_gives_an_invalid_finite_reading():
    x = jnp.array([1.0, 0.0, 0.0])
    r = sample_range(jax.random.PRNGKey(1), jnp.array([jnp.nan, 0.0, 0.0]), jnp.zeros(3),
                     jnp.ones(3), x, x, PARAMS)
    assert not bool(r.valid)
    assert np.isfinite(float(r.round_trip)) and np.isfinite(float(r.snr_db))


def test_jit_and_vmap_agree_with_the_plain_call_with_one_trace():
    chex.clear_trace_counter()
    fn = jax.jit(chex.assert_max_traces(
        lambda k, p, tx, rx: sample_range(k, p, tx, rx, jnp.array([1.0, 0, 0]),
                                          jnp.array([1.0, 0, 0]), PARAMS), n=1))
    rng = np.random.default_rng(0)
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    p, tx, rx = (jnp.asarray(rng.uniform(-0.3, 0.3, (8, 3)), jnp.float32) for _ in range(3))
    batched = jax.vmap(fn)(keys, p, tx, rx)
    for i in range(8):
        plain = sample_range(keys[i], p[i], tx[i], rx[i], jnp.array([1.0, 0, 0]),
                             jnp.array([1.0, 0, 0]), PARAMS)
        jitted = fn(keys[i], p[i], tx[i], rx[i])
        for a, b, c in zip(jax.tree.leaves(plain), jax.tree.leaves(jitted),
                           jax.tree.leaves(jax.tree.map(lambda x: x[i], batched))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-6, atol=1e-6)
