"""Fusion (§3 Step 3): Eq. 2 candidate mask and masked k-means (fn. 2)."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from sklearn.cluster import KMeans
from test_cloud import (
    GRID,
    INTR,
    carve_views,
    pixel_footprint,
    random_pile,
    random_views,
    voxel_index,
)

from rfusion_jax.fusion import (
    add_reading,
    candidate_mask,
    kmeans_inertia,
    masked_kmeans,
)
from rfusion_jax.types import RangeReading, VoxelGrid

DELTA = 0.035
cand_jit = jax.jit(candidate_mask, static_argnames=("delta", "voxel_size"))
kmeans_jit = jax.jit(masked_kmeans, static_argnames=("k", "iters"))


def round_trip64(x, tx, rx):
    return np.linalg.norm(x - tx, axis=-1) + np.linalg.norm(x - rx, axis=-1)


def make_readings(rng, tag, n_slots, n_valid, n_outliers=0, delta=DELTA):
    """Bistatic antenna pairs 0.3-0.5 m above the table and readings within δ of the truth,
    `n_outliers` of the valid ones off by more than 3δ; invalid slots hold garbage."""
    mid = rng.uniform([-0.3, -0.4, 0.3], [0.3, 0.4, 0.5], (n_slots, 3))
    yaw = rng.uniform(0, 2 * np.pi, n_slots)
    off = 0.04 * np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n_slots)], -1)
    tx, rx = mid + off, mid - off
    true = round_trip64(tag, tx, rx)
    rt = true + rng.uniform(-0.999 * delta, 0.999 * delta, n_slots)
    valid = np.arange(n_slots) < n_valid
    out = rng.permutation(n_valid)[:n_outliers]
    rt[out] = true[out] + rng.choice([-1, 1], n_outliers) * rng.uniform(3 * delta, 0.3, n_outliers)
    rt[~valid] = rng.uniform(-5, 5, np.sum(~valid))
    readings = RangeReading(round_trip=jnp.asarray(rt, jnp.float32),
                            snr_db=jnp.zeros(n_slots), valid=jnp.asarray(valid))
    return jnp.asarray(tx, jnp.float32), jnp.asarray(rx, jnp.float32), readings


# --- candidate mask --------------------------------------------------------------------------

def test_candidate_mask_matches_float64_eq2():
    rng = np.random.default_rng(0)
    points = rng.uniform([-0.35, -0.5, 0.0], [0.35, 0.5, 0.3], (5000, 3))
    tag = np.array([0.05, -0.1, 0.04])
    tx, rx, readings = make_readings(rng, tag, n_slots=6, n_valid=4, n_outliers=1)
    possible = rng.uniform(size=5000) < 0.8
    sizes = []
    for m in (0, 1, 2):
        ours = np.asarray(cand_jit(jnp.asarray(possible), jnp.asarray(points, jnp.float32), tx,
                                   rx, readings, delta=DELTA, max_outliers=m))
        err = np.abs(round_trip64(points[:, None], np.asarray(tx, np.float64),
                                  np.asarray(rx, np.float64))
                     - np.asarray(readings.round_trip, np.float64))          # (P, N)
        valid = np.asarray(readings.valid)
        ref = possible & (np.sum((err >= DELTA) & valid, -1) <= m)
        near = np.any(np.abs(err - DELTA)[:, valid] < 1e-5, -1)              # float32 ties
        assert np.all((ours == ref) | near), m
        sizes.append(ref.sum())
    assert sizes[0] <= sizes[1] <= sizes[2] and 0 < sizes[1] < possible.sum()


@pytest.mark.parametrize("seed", range(3))
def test_add_reading_counts_violations_like_float64_eq2(seed):
    """The environment's incremental Eq. 2 (one reading a step) against a float64 count over
    every reading at once."""
    rng = np.random.default_rng(10 + seed)
    points = rng.uniform([-0.35, -0.5, 0.0], [0.35, 0.5, 0.3], (4000, 3))
    tx, rx, readings = make_readings(rng, np.array([0.1, 0.0, 0.05]), n_slots=7, n_valid=5,
                                     n_outliers=2)
    count = jnp.zeros(len(points), jnp.uint8)
    add = jax.jit(add_reading, static_argnames="tolerance")
    for i in range(7):
        count = add(count, jnp.asarray(points, jnp.float32), tx[i], rx[i],
                    jax.tree.map(lambda x: x[i], readings), tolerance=DELTA)
    err = np.abs(round_trip64(points[:, None], np.asarray(tx, np.float64),
                              np.asarray(rx, np.float64)) - np.asarray(readings.round_trip))
    valid = np.asarray(readings.valid)
    ref = np.sum((err >= DELTA) & valid, -1)
    near = np.any(np.abs(err - DELTA)[:, valid] < 1e-5, -1)
    assert np.all((np.asarray(count) == ref) | near) and ref.max() >= 2


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_valid=st.integers(0, 8), n_outliers=st.integers(0, 2),
       voxel_size=st.sampled_from([0.01, 0.02, 0.05]))
def test_candidate_mask_keeps_true_tag_voxel_while_readings_within_delta(seed, n_valid,
                                                                         n_outliers, voxel_size):
    """A tag anywhere in its voxel (not at the centre) stays a candidate with δ + √3·h."""
    rng = np.random.default_rng(seed)
    grid = VoxelGrid(bounds=((-0.35, -0.5, 0.0), (0.35, 0.5, 0.3)), resolution=voxel_size)
    tag = rng.uniform([-0.35, -0.5, 0.0], [0.35, 0.5, 0.3])
    n_outliers = min(n_outliers, n_valid)
    tx, rx, readings = make_readings(rng, tag, 8, n_valid, n_outliers)
    i = voxel_index(grid, tag)
    centre = jnp.asarray(grid.centres()[i:i + 1])
    keep = cand_jit(jnp.ones(1, bool), centre, tx, rx, readings, delta=DELTA,
                    voxel_size=voxel_size, max_outliers=n_outliers)
    assert bool(keep[0])


def test_candidate_mask_without_widening_can_lose_an_off_centre_tag():
    """The widening is needed: at the voxel centre with plain δ a corner tag can drop out."""
    grid = VoxelGrid(bounds=((0.0, 0.0, 0.0), (0.05, 0.05, 0.05)), resolution=0.05)
    tag = np.array([0.001, 0.001, 0.001])
    tx = rx = np.array([[0.3, 0.3, 0.5]])
    d = round_trip64(tag, tx, rx) + 0.03     # within δ of the tag, 1 voxel-diagonal off centre
    readings = RangeReading(round_trip=jnp.asarray(d, jnp.float32), snr_db=jnp.zeros(1),
                            valid=jnp.ones(1, bool))
    c = jnp.asarray(grid.centres())
    args = (jnp.ones(1, bool), c, jnp.asarray(tx, jnp.float32), jnp.asarray(rx, jnp.float32),
            readings)
    assert not bool(candidate_mask(*args, delta=DELTA, voxel_size=0.0, max_outliers=0)[0])
    assert bool(candidate_mask(*args, delta=DELTA, voxel_size=0.05, max_outliers=0)[0])


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
@example(seed=1078591221)  # the first-view fit took a top for the table (before session 15)
def test_tag_under_a_pile_survives_carving_and_fusion_and_volume_never_grows(seed):
    """End to end: views carve, readings constrain; the tag's voxel stays; nothing grows."""
    rng = np.random.default_rng(seed)
    scene, boxes = random_pile(rng)
    shrink = 0.5 * math.sqrt(3) * GRID.resolution + pixel_footprint(INTR, 1.0)  # as test_cloud
    deep = [b for b in boxes if np.all(b[2] > shrink)]
    assume(deep)
    p, r, e, _ = sorted(deep, key=lambda b: not b[3])[0]  # a covered box when there is one
    tag = p + r @ rng.uniform(-(e - shrink), e - shrink)
    n_views = 4
    history = carve_views(scene, random_views(rng, n_views))
    tx, rx, readings = make_readings(rng, tag, n_views, n_views, n_outliers=1)
    centres = jnp.asarray(GRID.centres())
    i_tag = voxel_index(GRID, tag)
    previous = np.ones(GRID.num_voxels, bool)
    for k in range(1, n_views + 1):
        sub = RangeReading(round_trip=readings.round_trip,
                           snr_db=readings.snr_db, valid=readings.valid & (jnp.arange(n_views) < k))
        mask = np.asarray(cand_jit(history[k], centres, tx, rx, sub, delta=DELTA,
                                   voxel_size=GRID.resolution, max_outliers=1))
        assert not np.any(mask & ~previous), "candidate volume grew"
        previous = mask
        assert bool(history[k][i_tag]) and mask[i_tag]
    assert previous.sum() < GRID.num_voxels


def test_no_valid_readings_leave_the_dense_cloud_unchanged():
    rng = np.random.default_rng(1)
    possible = jnp.asarray(rng.uniform(size=GRID.num_voxels) < 0.5)
    tx, rx, readings = make_readings(rng, np.zeros(3), 5, 0)
    mask = cand_jit(possible, jnp.asarray(GRID.centres()), tx + jnp.nan, rx, readings,
                    delta=DELTA, voxel_size=0.03, max_outliers=0)
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(possible))


# --- masked k-means --------------------------------------------------------------------------

def blobs(rng, n=600, k=4):
    centres = rng.uniform(-0.3, 0.3, (k, 3))
    labels = rng.integers(k, size=n)
    return (centres[labels] + rng.normal(0, 0.04, (n, 3))).astype(np.float32)


@pytest.mark.parametrize("seed", range(5))
def test_masked_kmeans_reaches_sklearn_inertia_from_the_same_init(seed):
    rng = np.random.default_rng(seed)
    points = blobs(rng)
    mask = rng.uniform(size=len(points)) < 0.7
    init = points[mask][rng.choice(mask.sum(), 4, replace=False)]
    centres, valid = kmeans_jit(jax.random.key(0), jnp.asarray(points), jnp.asarray(mask),
                                k=4, iters=30, init=jnp.asarray(init))
    ref = KMeans(n_clusters=4, init=init.astype(np.float64), n_init=1, max_iter=300,
                 tol=0).fit(points[mask].astype(np.float64))
    ours = float(kmeans_inertia(jnp.asarray(points), jnp.asarray(mask), centres))
    assert bool(np.all(np.asarray(valid)))
    assert ours <= 1.05 * ref.inertia_, (ours, ref.inertia_)


@pytest.mark.parametrize("seed", range(3))
def test_masked_kmeans_plus_plus_init_is_competitive_with_sklearn(seed):
    rng = np.random.default_rng(seed + 10)
    points = blobs(rng)
    mask = np.ones(len(points), bool)
    centres, _ = kmeans_jit(jax.random.key(seed), jnp.asarray(points), jnp.asarray(mask),
                            k=4, iters=20)
    ref = KMeans(n_clusters=4, n_init=10, random_state=seed).fit(points.astype(np.float64))
    ours = float(kmeans_inertia(jnp.asarray(points), jnp.asarray(mask), centres))
    # k-means++ plus Lloyd can land in a local optimum; best of 10 restarts bounds it below
    assert ours <= 1.5 * ref.inertia_
    # and the masked-out points do not move the centres
    far = np.concatenate([points, np.full((50, 3), 9.0, np.float32)])
    centres_far, _ = kmeans_jit(jax.random.key(seed), jnp.asarray(far),
                                jnp.asarray(np.arange(len(far)) < len(points)), k=4, iters=20)
    assert np.all(np.abs(np.asarray(centres_far)) < 1.0)


def test_masked_kmeans_degenerate_inputs_are_flagged_and_finite():
    points = jnp.asarray(np.random.default_rng(0).normal(size=(100, 3)), jnp.float32)
    centres, valid = kmeans_jit(jax.random.key(0), points, jnp.zeros(100, bool), k=4, iters=5)
    assert not np.any(np.asarray(valid)) and np.all(np.isfinite(np.asarray(centres)))
    two = jnp.arange(100) < 2
    centres, valid = kmeans_jit(jax.random.key(0), points, two, k=4, iters=5)
    assert int(np.sum(np.asarray(valid))) == 2 and np.all(np.isfinite(np.asarray(centres)))
    chosen = np.asarray(centres)[np.asarray(valid)]
    np.testing.assert_allclose(np.sort(chosen, 0), np.sort(np.asarray(points[:2]), 0), atol=1e-6)
    nan_points = points.at[5].set(jnp.nan)
    centres, valid = kmeans_jit(jax.random.key(0), nan_points, jnp.ones(100, bool), k=4, iters=5)
    assert np.all(np.isfinite(np.asarray(centres)))


def test_eq2_then_kmeans_jit_vmap_agree_and_trace_once():
    rng = np.random.default_rng(2)
    centres = jnp.asarray(GRID.centres())
    possibles, txs, rxs, rts, vals = [], [], [], [], []
    for _ in range(3):
        possibles.append(jnp.asarray(rng.uniform(size=GRID.num_voxels) < 0.6))
        tx, rx, rd = make_readings(rng, rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.2], 5, 4)
        txs.append(tx), rxs.append(rx), rts.append(rd.round_trip), vals.append(rd.valid)
    possible, tx, rx = jnp.stack(possibles), jnp.stack(txs), jnp.stack(rxs)
    readings = RangeReading(round_trip=jnp.stack(rts), snr_db=jnp.zeros((3, 5)),
                            valid=jnp.stack(vals))
    keys = jax.random.split(jax.random.key(0), 3)

    def one(possible, tx, rx, readings, key):
        mask = candidate_mask(possible, centres, tx, rx, readings, DELTA, GRID.resolution, 1)
        return (mask, *masked_kmeans(key, centres, mask, 4, 10))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batch(*args):
        return jax.vmap(one)(*args)

    out = batch(possible, tx, rx, readings, keys)
    for i in range(3):
        plain = one(possible[i], tx[i], rx[i], jax.tree.map(lambda a: a[i], readings), keys[i])
        np.testing.assert_array_equal(np.asarray(out[0][i]), np.asarray(plain[0]))
        np.testing.assert_allclose(np.asarray(out[1][i]), np.asarray(plain[1]), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(out[2][i]), np.asarray(plain[2]))
    batch(possible, tx + 0.01, rx, readings, keys)
