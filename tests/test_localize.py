"""Robust trilateration against scipy's least_squares, and the stopping rule."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from rfusion_jax.config import LocalizeConfig
from rfusion_jax.localize import should_stop, trilaterate

PARAMS = LocalizeConfig()
N = 13
REACH_LO, REACH_HI = np.array([-0.35, -0.5, 0.3]), np.array([0.35, 0.5, 0.5])
BASELINE = np.array([0.04, 0.0, 0.0])


def problem(seed, n_valid, noise=0.0213):
    """Random tag, n_valid spread vantage points, noisy bistatic round trips (float64)."""
    rng = np.random.default_rng(seed)
    tag = rng.uniform([-0.3, -0.4, 0.03], [0.3, 0.4, 0.27])
    wrist = rng.uniform(REACH_LO, REACH_HI, (N, 3))
    tx, rx = wrist + BASELINE, wrist - BASELINE
    d = np.linalg.norm(tag - tx, axis=1) + np.linalg.norm(tag - rx, axis=1)
    d = d + rng.normal(0, noise, N)
    valid = np.arange(N) < n_valid
    init = tag + rng.normal(0, 0.05, 3)
    return tag, tx, rx, d, valid, init


def scipy_fit(tx, rx, d, init, loss, scale):
    def fun(p):
        return np.linalg.norm(p - tx, axis=1) + np.linalg.norm(p - rx, axis=1) - d
    return least_squares(fun, init, loss=loss, f_scale=scale, method="trf", xtol=1e-12,
                         ftol=1e-12, gtol=1e-12).x


_trilaterate = jax.jit(trilaterate, static_argnums=5)


def run(tx, rx, d, valid, init, params=PARAMS, bounds=None):
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    b = None if bounds is None else (f32(bounds[0]), f32(bounds[1]))
    return _trilaterate(f32(tx), f32(rx), f32(d), jnp.asarray(valid), f32(init), params, b)


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber", "cauchy"])
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_valid=st.integers(5, N))
@example(seed=8392, n_valid=5)
def test_trilaterate_reaches_scipys_robust_minimum(loss, seed, n_valid):
    tag, tx, rx, d, valid, init = problem(seed, n_valid)
    params = dataclasses.replace(PARAMS, loss=loss, max_outliers=0, iterations=30)
    est = run(tx, rx, d, valid, init, params)
    ref = scipy_fit(tx[valid], rx[valid], d[valid], init, loss, params.loss_scale)
    ours = np.asarray(est.position, np.float64)
    if np.linalg.norm(ours - ref) >= 1e-3:
        # The cost is not convex in p (ranges are nonlinear in p, and a non-convex ρ adds more):
        # from one start, two local solvers may settle in different local minima, e.g. the
        # mirror images across a near-planar antenna layout (seed 8392, 5 readings). Ours must
        # then be a local minimum itself: scipy started from it stays within 1 mm.
        local = scipy_fit(tx[valid], rx[valid], d[valid], ours, loss, params.loss_scale)
        assert np.linalg.norm(ours - local) < 1e-3
        return
    assert np.linalg.norm(ours - ref) < 1e-3
    r_ref = np.linalg.norm(ref - tx, axis=1) + np.linalg.norm(ref - rx, axis=1) - d
    np.testing.assert_allclose(np.asarray(est.residuals)[valid], r_ref[valid], atol=1e-3)
    assert np.all(np.asarray(est.residuals)[~valid] == 0)


WORKSPACE = (np.array([-0.35, -0.5, 0.0]), np.array([0.35, 0.5, 0.3]))


@pytest.mark.parametrize("n_out, min_exact", [(1, 0.985), (2, 0.97)])
def test_gross_outliers_are_rejected_and_the_fit_matches_scipy_on_the_rest(n_out, min_exact):
    """Over 200 fixed random problems with 9 readings, `n_out` of them lengthened by 25-40 cm
    (multipath): the rejected set is exactly the outliers in nearly every problem, the refit
    then equals scipy's robust fit on the clean readings, and a wrong fix is rarely called ok."""
    exact = wrong_but_ok = 0
    for seed in range(200):
        tag, tx, rx, d, valid, init = problem(seed, 9, noise=0.005)
        rng = np.random.default_rng(seed + 1)
        bad = rng.choice(9, n_out, replace=False)
        d[bad] += rng.uniform(0.25, 0.4, n_out)
        est = run(tx, rx, d, valid, init, bounds=WORKSPACE)
        rejected = set(np.flatnonzero(valid & ~np.asarray(est.inliers)))
        wrong_but_ok += bool(est.ok) and np.linalg.norm(np.asarray(est.position) - tag) > 0.03
        if rejected != set(bad):
            continue
        exact += 1
        if exact <= 20:
            keep = valid & np.asarray(est.inliers)
            ref = scipy_fit(tx[keep], rx[keep], d[keep], init, PARAMS.loss, PARAMS.loss_scale)
            assert np.linalg.norm(np.asarray(est.position) - ref) < 1e-3
            assert bool(est.ok)
    assert exact / 200 >= min_exact
    assert wrong_but_ok / 200 <= 0.015


def test_bounds_keep_the_estimate_inside_the_candidate_region():
    tag, tx, rx, d, valid, init = problem(5, 9)
    lo, hi = tag - 0.01, tag + 0.01
    lo[0] = tag[0] + 0.02  # a box that excludes the tag: the estimate sits on its face
    hi[0] = tag[0] + 0.05
    est = run(tx, rx, d, valid, np.clip(init, lo, hi), bounds=(lo, hi))
    p = np.asarray(est.position)
    assert np.all(p >= lo - 1e-6) and np.all(p <= hi + 1e-6)
    assert p[0] == pytest.approx(lo[0], abs=1e-5)


@pytest.mark.parametrize("case", ["none_valid", "one_valid", "two_valid", "coincident",
                                  "colinear", "nan_init"])
def test_degenerate_problems_are_flagged_and_finite(case):
    tag, tx, rx, d, valid, init = problem(11, 6, noise=0.0)
    if case == "none_valid":
        valid[:] = False
    elif case == "one_valid":
        valid[1:] = False
    elif case == "two_valid":
        valid[2:] = False
    elif case == "coincident":
        tx[:], rx[:] = tx[0], rx[0]
        d[:] = d[0]
    elif case == "colinear":  # antennas on one line: the tag can turn about it
        ys = np.linspace(-0.4, 0.4, N)[:, None]
        tx = np.c_[np.zeros(N), ys[:, 0], np.full(N, 0.4)]
        rx = tx.copy()
        d = 2 * np.linalg.norm(tag - tx, axis=1)
    elif case == "nan_init":
        init = np.full(3, np.nan)
    est = run(tx, rx, d, valid, init)
    assert not bool(est.ok)
    for leaf in jax.tree.leaves(est):
        assert np.all(np.isfinite(np.asarray(leaf, np.float32)))


def test_masked_slots_may_hold_nan():
    tag, tx, rx, d, valid, init = problem(2, 7)
    clean = run(tx, rx, d, valid, init)
    tx[~valid], d[~valid] = np.nan, np.inf
    dirty = run(tx, rx, d, valid, init)
    np.testing.assert_allclose(np.asarray(clean.position), np.asarray(dirty.position), atol=1e-6)
    assert bool(dirty.ok) and np.all(np.isfinite(np.asarray(dirty.residuals)))


def test_trilaterate_jit_and_vmap_agree_with_one_trace():
    probs = [problem(s, n) for s, n in ((0, 5), (1, 9), (2, 13), (3, 2))]
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    stacked = [jnp.stack([f32(p[i]) if i != 4 else jnp.asarray(p[i]) for p in probs])
               for i in range(1, 6)]
    fn = lambda tx, rx, d, v, init: trilaterate(tx, rx, d, v, init, PARAMS)
    chex.clear_trace_counter()
    jitted = jax.jit(chex.assert_max_traces(fn, n=1))
    batched = jax.vmap(fn)(*stacked)
    # Problem 3 has 2 readings for 3 unknowns: a line of minimisers, along which LM's
    # accept/reject ties fall by float rounding (XLA's -O0 of tests/conftest.py rounds the
    # jitted program differently), so there only the flag and a finite position must agree.
    for i in range(len(probs)):
        args = [a[i] for a in stacked]
        jit_out = jitted(*args)
        assert bool(jit_out.ok) == bool(batched.ok[i]) == (i != 3)
        assert np.all(np.isfinite(np.asarray(jit_out.position)))
        if i != 3:
            np.testing.assert_allclose(np.asarray(jit_out.position),
                                       np.asarray(batched.position[i]), atol=1e-5)
        if i in (0, 3):  # the un-jitted call is slow (op by op): one good, one degenerate
            plain = fn(*args)
            assert bool(plain.ok) == bool(jit_out.ok)
            if i != 3:
                np.testing.assert_allclose(np.asarray(plain.position),
                                           np.asarray(jit_out.position), atol=1e-5)


def stop_reference(estimates, valid, tol, consecutive):
    """(tol, consecutive×) of §8.2, as a plain loop over the newest estimates."""
    if not all(valid[-consecutive:]):
        return False
    window = estimates[-consecutive:]
    return all(np.linalg.norm(window[i + 1] - window[i]) < tol for i in range(consecutive - 1))


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), consecutive=st.integers(2, 3),
       tol=st.sampled_from([0.01, 0.04, 0.06]))
def test_should_stop_matches_the_rule(seed, consecutive, tol):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.3, 0.3, 3)
    estimates = base + rng.normal(0, rng.choice([0.005, 0.02, 0.1]), (6, 3))
    valid = rng.random(6) < 0.8
    got = should_stop(jnp.asarray(estimates, jnp.float32), jnp.asarray(valid), tol, consecutive)
    assert bool(got) == stop_reference(estimates, valid, tol, consecutive)


def test_should_stop_needs_valid_recent_estimates():
    est = jnp.zeros((5, 3))
    assert bool(should_stop(est, jnp.ones(5, bool)))
    assert not bool(should_stop(est, jnp.array([True, True, True, True, False])))
    assert not bool(should_stop(est.at[-1].set(0.05), jnp.ones(5, bool)))
    with pytest.raises(ValueError):
        should_stop(est, jnp.ones(5, bool), consecutive=1)


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber", "cauchy"])
def test_robust_loss_derivatives_match_finite_differences(loss):
    from rfusion_jax.localize import robust_loss

    z = np.concatenate([np.linspace(0.01, 0.9, 20), np.linspace(1.1, 50.0, 20)])
    rho, d1, d2 = (np.asarray(x, np.float64) for x in robust_loss(jnp.asarray(z), loss))
    h = 2e-3 * (1 + z)  # float32: steps large enough to beat rounding
    up = np.asarray(robust_loss(jnp.asarray(z + h, jnp.float32), loss)[0], np.float64)
    down = np.asarray(robust_loss(jnp.asarray(z - h, jnp.float32), loss)[0], np.float64)
    np.testing.assert_allclose(d1, (up - down) / (2 * h), rtol=1e-2, atol=1e-4)
    d1_up = np.asarray(robust_loss(jnp.asarray(z + h, jnp.float32), loss)[1], np.float64)
    d1_down = np.asarray(robust_loss(jnp.asarray(z - h, jnp.float32), loss)[1], np.float64)
    np.testing.assert_allclose(d2, (d1_up - d1_down) / (2 * h), rtol=2e-2, atol=1e-3)
    # scipy's definitions (scipy/optimize/_lsq/least_squares.py) in float64.
    expect = {"linear": z, "soft_l1": 2 * (np.sqrt(1 + z) - 1), "cauchy": np.log1p(z),
              "huber": np.where(z <= 1, z, 2 * np.sqrt(z) - 1)}[loss]
    np.testing.assert_allclose(rho, expect, rtol=1e-5)
