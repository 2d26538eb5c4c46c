"""Dense RF-visual fusion (§3 Step 3): the candidate mask of Eq. 2 and masked k-means (fn. 2).

Eq. 2 with the bistatic antennas of fn. 11: a point x is consistent with reading i when
| ‖x − tx_i‖ + ‖x − rx_i‖ − d_i | < δ. The candidate set I is the part of the dense cloud that is
consistent with every valid reading except at most `max_outliers` of them.

Discretisation: candidates are voxels, tested at their centres c. The round trip
f(x) = ‖x − tx‖ + ‖x − rx‖ has ‖∇f‖ <= 2, and every point of a cube of edge h lies within √3·h/2
of its centre, so |f(x) − f(c)| <= √3·h over the cell. Testing the centre against δ + √3·h
(`voxel_size=h`) keeps every voxel whose cell meets the δ-shell: a tag anywhere in a voxel
stays a candidate while its readings are within δ. Pass voxel_size=0 to test points exactly.

Offers `add_reading` (Eq. 2 one reading at a time, as the search environment runs it),
`candidate_mask` (every reading at once), `violates`, `shell_violations` and
`reading_tolerance`; and `masked_kmeans` with `kmeans_plus_plus`, `kmeans_inertia` and
`cluster_labels` (fn. 2).
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

from rfusion_jax.rf import round_trip_distance, squared_norm
from rfusion_jax.types import RangeReading


def reading_tolerance(delta: float, voxel_size: float) -> float:
    """Eq. 2's δ widened by the round trip's largest change within a voxel, √3·h."""
    return delta + math.sqrt(3.0) * voxel_size


def violates(points: jax.Array, tx: jax.Array, rx: jax.Array, round_trip: jax.Array,
             tolerance: float) -> jax.Array:
    """(P,) bool: the points outside one reading's shell, |f(x) − d| >= tolerance (Eq. 2).

    Args:
      points: (P, 3) points tested, e.g. voxel centres (m, world).
      tx: (3,) transmit antenna position of the reading (m).
      rx: (3,) receive antenna position of the reading (m).
      round_trip: () the reading's round trip d (m).
      tolerance: δ widened for the voxel size (m, `reading_tolerance(rf.delta,
        fusion.voxel_size)`).

    Returns:
      (P,) bool, True where the point is inconsistent with the reading.
    """
    rt = jax.vmap(round_trip_distance, (0, None, None))(points, tx, rx)
    return jnp.abs(rt - round_trip) >= tolerance


def shell_violations(points: jax.Array, tx: jax.Array, rx: jax.Array, readings: RangeReading,
                     tolerance: float) -> jax.Array:
    """(P,) int32: how many valid readings each point violates (`violates`, Eq. 2).

    Args:
      points: (P, 3) points tested, e.g. voxel centres (m, world).
      tx: (N, 3) transmit antenna positions, one per reading (m).
      rx: (N, 3) receive antenna positions, one per reading (m).
      readings: `RangeReading` with (N,) round_trip (m) and valid; invalid ones count nothing.
      tolerance: δ widened for the voxel size (m, `reading_tolerance`).

    Returns:
      (P,) int32 count of violated valid readings.
    """
    bad = jax.vmap(violates, (None, 0, 0, 0, None))(points, tx, rx, readings.round_trip,
                                                    tolerance)     # (N, P)
    return jnp.sum(bad & readings.valid[:, None], axis=0)


def add_reading(violations: jax.Array, points: jax.Array, tx: jax.Array, rx: jax.Array,
                reading: RangeReading, tolerance: float) -> jax.Array:
    """Eq. 2 incrementally: the (P,) uint8 count of violated valid readings after one more
    (saturating at 250), so that a search step costs O(P) whatever the number of readings;
    `candidate_mask` is the same test over every reading at once.

    Args:
      violations: (P,) uint8 count so far (`SearchState.violations`, zeros at reset).
      points: (P, 3) points tested, the voxel centres (m, world).
      tx: (3,) transmit antenna position of the new reading (m).
      rx: (3,) receive antenna position of the new reading (m).
      reading: the new `RangeReading` (() round_trip in m, valid); an invalid one adds nothing.
      tolerance: δ widened for the voxel size (m, `reading_tolerance(rf.delta,
        fusion.voxel_size)`).

    Returns:
      (P,) uint8 updated count; a voxel is a candidate while it is possible and its count is at
      most fusion.max_outlier_readings.
    """
    bad = violates(points, tx, rx, reading.round_trip, tolerance) & reading.valid
    return jnp.minimum(violations + bad.astype(jnp.uint8), 250).astype(jnp.uint8)


def candidate_mask(possible: jax.Array, voxel_centres: jax.Array, tx: jax.Array, rx: jax.Array,
                   readings: RangeReading, delta: float = 0.035, voxel_size: float = 0.0,
                   max_outliers: int | jax.Array = 1) -> jax.Array:
    """The candidate set I of Eq. 2: possible voxels consistent with the range readings.

    Args:
      possible: (V,) bool dense cloud (from `cloud.carve`).
      voxel_centres: (V, 3) voxel centres (`VoxelGrid.centres()`), or any points.
      tx, rx: (N, 3) transmit and receive antenna positions per vantage-point slot.
      readings: `RangeReading` with (N,) round_trip and valid; invalid slots are ignored.
      delta: δ of Eq. 1-2 (config rf.delta).
      voxel_size: h; the test uses δ + √3·h (module docstring), 0 for exact points.
      max_outliers: a candidate may violate at most this many valid readings
        (config fusion.max_outlier_readings); may be traced.

    Returns:
      (V,) bool. With no more valid readings than `max_outliers`, the RF gives no constraint
      and the mask equals `possible`. Adding views or readings never adds a candidate.
    """
    chex.assert_rank([possible, voxel_centres, tx, rx, readings.round_trip, readings.valid],
                     [1, 2, 2, 2, 1, 1])
    tol = reading_tolerance(delta, voxel_size)
    valid = readings.valid & jnp.isfinite(readings.round_trip) \
        & jnp.all(jnp.isfinite(tx), -1) & jnp.all(jnp.isfinite(rx), -1)
    readings = RangeReading(round_trip=jnp.where(valid, readings.round_trip, 0.0),
                            snr_db=readings.snr_db, valid=valid)
    tx, rx = jnp.where(valid[:, None], tx, 0.0), jnp.where(valid[:, None], rx, 0.0)
    return possible & (shell_violations(voxel_centres, tx, rx, readings, tol) <= max_outliers)


def _sq_dist(points: jax.Array, centres: jax.Array) -> jax.Array:
    """(P, k) squared distances, without cancellation trouble at small scales."""
    return squared_norm(points[:, None, :] - centres[None, :, :])


def kmeans_plus_plus(key: jax.Array, points: jax.Array, mask: jax.Array, k: int) -> jax.Array:
    """k-means++ seeding over the masked points: (k, 3) initial centres (0 if mask is empty)."""
    w = mask.astype(points.dtype)
    keys = jax.random.split(key, k)

    def pick(weights, key):
        logits = jnp.where(weights > 0, jnp.log(jnp.where(weights > 0, weights, 1.0)), -jnp.inf)
        logits = jnp.where(jnp.any(weights > 0), logits, 0.0)
        return points[jax.random.categorical(key, logits)]

    first = pick(w, keys[0])
    centres = jnp.tile(first, (k, 1))
    d2 = _sq_dist(points, first[None])[:, 0]
    for j in range(1, k):  # k is static and small (fn. 2: 4)
        # masked points, weighted by D²; if all masked points coincide with centres, uniform
        weights = jnp.where(jnp.sum(w * d2) > 0, w * d2, w)
        c = pick(weights, keys[j])
        centres = centres.at[j].set(c)
        d2 = jnp.minimum(d2, _sq_dist(points, c[None])[:, 0])
    return jnp.where(jnp.any(mask), centres, 0.0)


def masked_kmeans(key: jax.Array, points: jax.Array, mask: jax.Array, k: int = 4,
                  iters: int = 10, init: jax.Array | None = None
                  ) -> tuple[jax.Array, jax.Array]:
    """k-means over the masked points with a fixed number of Lloyd iterations (fn. 2).

    Args:
      key: PRNG key for k-means++ seeding (unused when `init` is given).
      points: (P, 3) e.g. voxel centres; mask: (P,) bool, the candidates.
      k, iters: static cluster count and Lloyd iterations.
      init: optional (k, 3) initial centres instead of k-means++.

    Returns:
      centres (k, 3) and valid (k,) bool: a centre is valid when the final assignment gives it
      at least one point. A centre left without points keeps its previous position. Empty mask:
      every centre invalid, centres finite.
    """
    chex.assert_rank([points, mask], [2, 1])
    mask = mask & jnp.all(jnp.isfinite(points), axis=-1)
    pts = jnp.where(mask[:, None], points, 0.0)
    centres = kmeans_plus_plus(key, pts, mask, k) if init is None else jnp.asarray(init, pts.dtype)
    w = mask.astype(pts.dtype)

    def assign(centres):
        nearest = jnp.argmin(_sq_dist(pts, centres), -1)
        return jax.nn.one_hot(nearest, k, dtype=pts.dtype) * w[:, None]

    def lloyd(centres, _):
        onehot = assign(centres)                                          # (P, k)
        counts = jnp.sum(onehot, 0)
        means = (onehot.T @ pts) / jnp.maximum(counts, 1.0)[:, None]
        return jnp.where(counts[:, None] > 0, means, centres), None

    centres, _ = jax.lax.scan(lloyd, centres, None, length=iters)
    valid = jnp.sum(assign(centres), 0) > 0
    return centres, valid


def kmeans_inertia(points: jax.Array, mask: jax.Array, centres: jax.Array) -> jax.Array:
    """Σ over masked points of the squared distance to the nearest centre."""
    return jnp.sum(jnp.where(mask, jnp.min(_sq_dist(points, centres), -1), 0.0))


def cluster_labels(points: jax.Array, mask: jax.Array, centres: jax.Array,
                   centre_valid: jax.Array) -> jax.Array:
    """(P,) int32 index of the nearest valid centre for masked points, -1 elsewhere."""
    d2 = jnp.where(centre_valid[None, :], _sq_dist(points, centres), jnp.inf)
    labels = jnp.argmin(d2, -1).astype(jnp.int32)
    return jnp.where(mask & jnp.any(centre_valid), labels, -1)
