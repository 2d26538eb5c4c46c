"""RF-DOP (Eq. 3-5), visual extent and displacement (Eq. 6) against float64 numpy."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rfusion_jax.features import displacement, rf_dop, visual_extent

CAP = 1.0
N = 8


def dop_reference(antennas, half_ranges, centre):
    """Eq. 3-5 in float64 with an explicit inverse."""
    a = (antennas - centre) / half_ranges[:, None]  # Eq. 3
    q = np.linalg.inv(a.T @ a)                      # Eq. 4
    return np.sqrt(np.diag(q))                      # Eq. 5 per axis (fn. 4)


def random_geometry(rng, n_valid):
    antennas = np.zeros((N, 3))
    antennas[:n_valid] = rng.uniform([-0.35, -0.5, 0.3], [0.35, 0.5, 0.5], (n_valid, 3))
    centre = rng.uniform([-0.35, -0.5, 0.0], [0.35, 0.5, 0.3])
    half = np.ones(N)
    half[:n_valid] = np.linalg.norm(antennas[:n_valid] - centre, axis=1) + rng.normal(
        0, 0.01, n_valid)
    valid = np.arange(N) < n_valid
    return antennas, half, centre, valid


def as32(*xs):
    return [jnp.asarray(x, jnp.float32) if x.dtype != bool else jnp.asarray(x) for x in xs]


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, N))
def test_rf_dop_matches_eq3_to_5(seed, n_valid):
    rng = np.random.default_rng(seed)
    antennas, half, centre, valid = random_geometry(rng, n_valid)
    rows = (antennas[:n_valid] - centre) / half[:n_valid, None]
    lam = np.linalg.eigvalsh(rows.T @ rows)
    sig, ok = rf_dop(*as32(antennas, half, centre, valid), cap=1e6, singular_tol=1e-6)
    if lam[0] / lam[-1] < 1e-7:  # singular in float64 too: capped and flagged
        assert not bool(ok)
        return
    assume(lam[0] / lam[-1] > 1e-5)  # skip the float32 grey zone around the tolerance
    assert bool(ok)
    expect = dop_reference(antennas[:n_valid], half[:n_valid], centre)
    # float32 eigen-decomposition: relative error grows with the condition number of AᵀA.
    np.testing.assert_allclose(np.asarray(sig), expect, rtol=2e-6 * lam[-1] / lam[0] + 1e-4)


def test_rf_dop_is_larger_for_a_narrow_aperture():
    centre = np.array([0.0, 0.0, 0.1])
    narrow = np.array([[0.0, 0.0, 0.4], [0.02, 0.0, 0.4], [0.0, 0.02, 0.41]])
    wide = np.array([[-0.3, 0.0, 0.4], [0.3, 0.0, 0.4], [0.0, 0.4, 0.45]])
    for name, ant in (("narrow", narrow), ("wide", wide)):
        half = np.linalg.norm(ant - centre, axis=1)
        sig, ok = rf_dop(*as32(ant, half, centre, np.ones(3, bool)), cap=1e6)
        assert bool(ok), name
        if name == "narrow":
            narrow_dop = float(jnp.linalg.norm(sig))
        else:
            assert float(jnp.linalg.norm(sig)) < narrow_dop


@pytest.mark.parametrize("case", ["coincident", "colinear", "one_valid", "none_valid",
                                  "two_valid", "nan_in_masked_slot", "zero_range"])
def test_rf_dop_degenerate_input_is_capped_flagged_and_finite(case):
    rng = np.random.default_rng(7)
    antennas, half, centre, valid = random_geometry(rng, 5)
    if case == "coincident":
        antennas[:5] = antennas[0]
    elif case == "colinear":  # points on a line through the centre: rows all parallel
        d = rng.normal(size=3)
        antennas[:5] = centre + np.outer(np.linspace(0.3, 0.7, 5), d / np.linalg.norm(d))
    elif case == "one_valid":
        valid[1:] = False
    elif case == "none_valid":
        valid[:] = False
    elif case == "two_valid":
        valid[2:] = False
    elif case == "nan_in_masked_slot":
        valid[:] = np.arange(N) < 2
        antennas[3], half[4] = np.nan, np.nan
    elif case == "zero_range":
        half[:] = 0.0
    sig, ok = rf_dop(*as32(antennas, half, centre, valid), cap=CAP)
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(sig), CAP)


def test_rf_dop_ignores_whatever_masked_slots_hold():
    rng = np.random.default_rng(3)
    antennas, half, centre, valid = random_geometry(rng, 5)
    base, _ = rf_dop(*as32(antennas, half, centre, valid), cap=1e6)
    antennas[5:], half[5:] = np.nan, -3.0
    junk, ok = rf_dop(*as32(antennas, half, centre, valid), cap=1e6)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(base), np.asarray(junk), rtol=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_visual_extent_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (64, 3))
    mask = rng.random(64) < rng.uniform(0.05, 1.0)
    ext, ok = visual_extent(jnp.asarray(mask), jnp.asarray(pts, jnp.float32))
    if mask.any():
        expect = pts[mask].max(0) - pts[mask].min(0)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(ext), expect, atol=1e-6)
    else:
        assert not bool(ok) and np.all(np.asarray(ext) == 0)


def test_visual_extent_of_nothing_is_zero_and_flagged():
    pts = jnp.full((10, 3), jnp.nan)
    ext, ok = visual_extent(jnp.ones(10, bool), pts)
    assert not bool(ok) and np.all(np.asarray(ext) == 0)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_displacement_is_eq6(seed):
    rng = np.random.default_rng(seed)
    gripper, centres = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, (4, 3))
    valid = rng.random(4) < 0.6
    centres_in = centres.copy()
    centres_in[~valid] = np.nan  # masked slots may hold anything
    disp, ok = displacement(jnp.asarray(gripper, jnp.float32), jnp.asarray(centres_in, jnp.float32),
                            jnp.asarray(valid))
    if valid.any():
        expect = np.mean([gripper - c for c in centres[valid]], axis=0)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(disp), expect, atol=1e-6)
    else:
        assert not bool(ok) and np.all(np.asarray(disp) == 0)


def test_features_jit_and_vmap_agree_with_one_trace():
    rng = np.random.default_rng(0)
    batch = [random_geometry(rng, n) for n in (3, 4, 5, 8, 2)]
    args = [jnp.stack(x) for x in zip(*[as32(*b) for b in batch])]
    chex.clear_trace_counter()
    jitted = jax.jit(chex.assert_max_traces(rf_dop, n=1))
    vm_sig, vm_ok = jax.vmap(rf_dop)(*args)
    for i in range(len(batch)):
        one = [a[i] for a in args]
        p_sig, p_ok = rf_dop(*one)
        j_sig, j_ok = jitted(*one)
        np.testing.assert_allclose(np.asarray(p_sig), np.asarray(j_sig), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(p_sig), np.asarray(vm_sig[i]), rtol=1e-5)
        assert bool(p_ok) == bool(j_ok) == bool(vm_ok[i])
