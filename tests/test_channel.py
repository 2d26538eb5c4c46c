"""The wideband channel model (rfusion_jax/channel.py) and the time-of-flight estimator
(rfusion_jax/tof.py) against float64 numpy references: issue 17's acceptance tests 1-6."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import spearmanr

from rfusion_jax.channel import (
    TAG_SKIN,
    channel_reading,
    fresnel_transmission,
    line_of_sight,
    round_trip_channel,
    slab_reflection,
)
from rfusion_jax.config import config_from_dict
from rfusion_jax.tof import C, crlb_position, estimate_round_trip, hop_frequencies
from rfusion_jax.types import GEOM_BOX, Scene

CFG = config_from_dict({"rf": {"model": "channel"}})
CH = CFG.channel
FREQS = hop_frequencies(CH)
K = FREQS.size
N = 2048  # channels per estimator test: one compiled batch
ESTIMATE = jax.jit(jax.vmap(lambda h, v: estimate_round_trip(jnp.asarray(FREQS, jnp.float32),
                                                             h, v, CH)))


def _paths(d, amp):
    """(n, K) float64 channels Σ_i amp_i exp(−j 2π f d_i / c) for d, amp (n, P)."""
    return np.sum(amp[..., None] * np.exp(-2j * np.pi * FREQS * d[..., None] / C), axis=1)


def _noise(rng, n, snr):
    return np.sqrt(0.5 / snr) * (rng.normal(size=(n, K)) + 1j * rng.normal(size=(n, K)))


# --- 1, 2: the estimator on synthetic channels --------------------------------------------------

def test_noiseless_single_path_at_any_phase_with_masked_hops_is_exact():
    rng = np.random.default_rng(0)
    n = N
    d = rng.uniform(0.2, 3.5, (n, 1))
    h = _paths(d, np.exp(2j * np.pi * rng.uniform(size=(n, 1))))
    valid = rng.uniform(size=(n, K)) < 0.5
    pair = rng.integers(0, K - 1, n)  # two adjacent hops: no alias within 4 m (c / 27 MHz)
    valid[np.arange(n), pair] = valid[np.arange(n), pair + 1] = True
    est = ESTIMATE(h.astype(np.complex64), valid)
    assert np.all(np.asarray(est.ok))
    assert np.max(np.abs(np.asarray(est.round_trip) - d[:, 0])) < 1e-3


@pytest.mark.parametrize("snr_db", [10.0, 20.0, 30.0, 40.0])
def test_thermal_noise_error_meets_the_cramer_rao_bound(snr_db):
    rng = np.random.default_rng(int(snr_db))
    n, snr = N, 10 ** (snr_db / 10)
    d = rng.uniform(0.3, 2.5, (n, 1))
    h = _paths(d, np.exp(2j * np.pi * rng.uniform(size=(n, 1)))) + _noise(rng, n, snr)
    err = np.asarray(ESTIMATE(h.astype(np.complex64), np.ones((n, K), bool)).round_trip) - d[:, 0]
    bound = C / (2 * np.pi * np.std(FREQS) * np.sqrt(2 * K * snr))  # issue 17, test 1
    assert np.std(err) == pytest.approx(bound, rel=0.15)


def test_a_reflection_of_half_the_amplitude_does_not_capture_the_estimate():
    rng = np.random.default_rng(2)
    n = N
    d = rng.uniform(0.3, 2.0, n)
    amp = np.stack([np.ones(n), 0.5 * np.exp(2j * np.pi * rng.uniform(size=n))], axis=1)
    h = _paths(np.stack([d, d + 1.5], axis=1), amp) + _noise(rng, n, 1e3)  # 30 dB
    err = np.asarray(ESTIMATE(h.astype(np.complex64), np.ones((n, K), bool)).round_trip) - d
    assert np.percentile(np.abs(err), 90) < 0.01


# --- 3: items and the table ----------------------------------------------------------------------

def _scene(boxes, table=True):
    """Boxes ((half-extents), (centre)) as a Scene with static slot types."""
    m = len(boxes)
    return Scene(geom_type=jnp.full(m, GEOM_BOX, jnp.int32),
                 size=jnp.asarray([b[0] for b in boxes], jnp.float32).reshape(m, 3),
                 pos=jnp.asarray([b[1] for b in boxes], jnp.float32).reshape(m, 3),
                 rot=jnp.tile(jnp.eye(3), (m, 1, 1)), active=jnp.ones(m, bool),
                 table_active=jnp.asarray(table), table_half=jnp.zeros(2),
                 slot_types=(GEOM_BOX,) * m)


QUIET = config_from_dict({"rf": {"model": "channel"},
                          "channel": {"tag_delay_std": 0.0, "integration_db": 80.0}})
AXIS = jnp.array([1.0, 0.0, 0.0])


def test_a_slab_over_the_tag_adds_its_excess_optical_path():
    """3 cm of index 1.58 over the tag, antennas overhead: +2 · 0.58 · 3 cm ≈ 3.5 cm (straight
    rays: each link's chord is 3 cm / cos θ)."""
    tag = np.array([0.0, 0.0, 0.001])
    slab = _scene([((0.4, 0.4, 0.015), (0.0, 0.0, 0.027))], table=False)  # 1 cm above
    material = jnp.array([[1.58, 0.0]])
    cfg = config_from_dict({"rf": {"model": "channel"}, "channel": {
        "tag_delay_std": 0.0, "integration_db": 80.0, "multipath_scale": 0.0}})
    read = jax.jit(channel_reading, static_argnums=(8, 9))  # one compile for the three poses
    for x in (-0.05, 0.0, 0.08):
        tx, rx = np.array([x + 0.04, 0.0, 0.45]), np.array([x - 0.04, 0.0, 0.45])
        r = read(jax.random.PRNGKey(0), *(jnp.asarray(v, jnp.float32) for v in (tag, tx, rx)),
                 AXIS, AXIS, slab, material, cfg.rf, cfg.channel)
        dist = [np.linalg.norm(tag - a) for a in (tx, rx)]
        excess = sum(0.58 * 0.03 * d / (0.45 - 0.001) for d in dist)
        assert bool(r.valid)
        assert float(r.round_trip) - sum(dist) == pytest.approx(excess, abs=1e-3)


@pytest.mark.parametrize("x", [-0.2, 0.0, 0.15, 0.3])
def test_a_tag_on_a_metal_item_is_blocked_by_it_only_from_its_far_side(x):
    """A tag 1 mm inside its item's surface (`envs.scenes.tags.surface_tag`): on the face
    towards the antennas its own item, metal, does not block it (that inset was a chord of
    e^{-1} per way); on the far face, the item's 2 cm of metal do."""
    box = _scene([((0.05, 0.03, 0.01), (0.0, 0.0, 0.01))], table=False)
    metal = jnp.array([[1.0, 1000.0]])
    freqs = jnp.asarray(hop_frequencies(QUIET.channel), jnp.float32)
    a = jnp.array([x, 0.1, 0.45])
    near, far = jnp.array([0.02, 0.0, 0.019]), jnp.array([0.02, 0.0, 0.001])
    assert np.abs(np.asarray(fresnel_transmission(freqs, a, near, box, metal))).min() > 0.99
    assert np.abs(np.asarray(fresnel_transmission(freqs, a, far, box, metal))).max() < 1e-3


def _segment_meets_box(a, b, half, centre):
    """numpy slab test: does the segment a → b pass through the axis-aligned box?"""
    d = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (centre - half - a) / d, (centre + half - a) / d
    lo = np.where(d == 0, np.where(np.abs(a - centre) <= half, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(d == 0, np.where(np.abs(a - centre) <= half, np.inf, -np.inf), np.maximum(t1, t2))
    return max(lo.max(), 0.0) < min(hi.min(), 1.0)


def test_line_of_sight_is_a_reading_whose_direct_paths_cross_no_item():
    """`line_of_sight` holds exactly where both ways' Fresnel transmission is 1 at every hop;
    a direct path whose central line crosses the box (numpy slab test, stopping `TAG_SKIN`
    short of the tag) is never line of sight; the tag on its box's near face is, on its far
    face is not."""
    half, centre = np.array([0.05, 0.03, 0.04]), np.array([0.0, 0.0, 0.04])
    box = _scene([(tuple(half), tuple(centre))], table=False)
    lossy = jnp.array([[1.5, 5.0]])
    freqs = jnp.asarray(hop_frequencies(QUIET.channel), jnp.float32)
    sight = jax.jit(lambda p, tx, rx: line_of_sight(p, tx, rx, box, QUIET.channel))
    trans = jax.jit(jax.vmap(lambda a, p: fresnel_transmission(freqs, a, p, box, lossy),
                             in_axes=(0, None)))
    rng = np.random.default_rng(3)
    crossed = clear = 0
    for _ in range(60):
        p = rng.uniform([-0.1, -0.06, 0.0], [0.1, 0.06, 0.1])
        w = rng.uniform([-0.35, -0.5, 0.3], [0.35, 0.5, 0.5])
        tx, rx = w + [0.04, 0.0, 0.0], w - [0.04, 0.0, 0.0]
        args = [jnp.asarray(v, jnp.float32) for v in (p, tx, rx)]
        los = bool(sight(*args))
        t = np.asarray(trans(jnp.stack(args[1:]), args[0]))
        assert los == bool(np.all(np.abs(t - 1.0) < 1e-6))
        ends = [p - TAG_SKIN * (p - a) / np.linalg.norm(p - a) for a in (tx, rx)]
        if any(_segment_meets_box(a, e, half, centre) for a, e in zip((tx, rx), ends)):
            crossed += 1
            assert not los
        clear += los
    assert crossed > 5 and clear > 5  # both kinds were drawn
    tx, rx = jnp.array([0.06, 0.0, 0.45]), jnp.array([-0.02, 0.0, 0.45])
    assert bool(sight(jnp.array([0.02, 0.0, 0.079]), tx, rx))
    assert not bool(sight(jnp.array([0.02, 0.0, 0.001]), tx, rx))


@pytest.mark.parametrize("height", [0.02, 0.08, 0.15, 0.25])
def test_the_tables_image_matches_the_two_ray_channel(height):
    """Direct + table image per link (float64: spreading, Γ of a chipboard slab), product of
    the two links; the estimate on the model's channel equals the estimate on the analytic one."""
    tag = np.array([0.02, -0.01, height])
    empty = _scene([((0.01, 0.01, 0.01), (0.3, 0.4, 0.01))]).replace(
        active=jnp.zeros(1, bool))
    tx, rx = np.array([0.1, 0.0, 0.45]), np.array([0.02, 0.0, 0.45])
    ch = QUIET.channel
    freqs, h = round_trip_channel(jnp.asarray(tag, jnp.float32), jnp.asarray(tx, jnp.float32),
                                  jnp.asarray(rx, jnp.float32), AXIS, AXIS, empty,
                                  jnp.zeros((1, 2)), QUIET.rf, ch)
    n, t = ch.table_index, ch.table_thickness
    r = (1 - n) / (1 + n)
    e = np.exp(-2j * 2 * np.pi * FREQS * n * t / C)
    gamma = r * (1 - e) / (1 - r**2 * e)
    image = tag * [1, 1, -1]

    def link(a):
        def one(p):
            u = (p - a) / np.linalg.norm(p - a)
            t_perp, a_perp = AXIS - AXIS @ u * u, AXIS - AXIS @ u * u
            pol = np.sqrt(np.clip((t_perp @ a_perp) ** 2 / (a_perp @ a_perp), 1e-4, 1))
            dist = np.linalg.norm(p - a)
            return pol * QUIET.rf.ref_distance / dist * np.exp(-2j * np.pi * FREQS * dist / C)
        return one(tag) + ch.multipath_scale * gamma * one(image)

    ref = link(tx) * link(rx)
    np.testing.assert_allclose(np.asarray(h), ref, rtol=2e-4, atol=1e-6)
    both = np.zeros((N, K), np.complex64)
    both[0], both[1] = np.asarray(h), ref
    est = ESTIMATE(both, np.ones((N, K), bool)).round_trip
    assert float(est[0]) == pytest.approx(float(est[1]), abs=1e-3)
    np.testing.assert_allclose(np.asarray(slab_reflection(jnp.asarray(FREQS, jnp.float32), n,
                                                          t)), gamma, rtol=1e-4)


# --- 4, 5: readings in a small pile ---------------------------------------------------------------

PILE = _scene([((0.05, 0.04, 0.02), (0.0, 0.0, 0.02)), ((0.1, 0.07, 0.015), (0.12, 0.05, 0.015)),
               ((0.04, 0.04, 0.04), (-0.1, -0.08, 0.04)), ((0.12, 0.06, 0.05), (0.0, 0.0, 0.09))])
PAPER = jnp.tile(jnp.array([[1.55, 0.8]]), (4, 1))
LOS_TAG, NLOS_TAG = jnp.array([0.12, 0.05, 0.031]), jnp.array([0.0, 0.0, 0.001])


@jax.jit
def _reading_errors(keys, tag, tag_axis, wrists, yaw):
    """(valid, round-trip error) of readings of `tag` in PILE from antennas at `wrists` (N, 3)
    turned by `yaw`; one compiled program for every test."""
    def one(k, w):
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        off = jnp.array([0.04 * c, 0.04 * s, 0.0])
        axis = jnp.array([c, s, 0.0])
        r = channel_reading(k, tag, w + off, w - off, tag_axis, axis, PILE, PAPER, CFG.rf,
                            CFG.channel)
        true = jnp.linalg.norm(tag - w - off) + jnp.linalg.norm(tag - w + off)
        return r.valid, r.round_trip - true
    return jax.vmap(one)(keys, wrists)


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(4)
    return jnp.asarray(rng.uniform([-0.3, -0.4, 0.3], [0.3, 0.4, 0.5], (400, 3)), jnp.float32)


def test_errors_belong_to_the_geometry_and_decorrelate_with_displacement(poses):
    tag_axis = jnp.array([1.0, 0.0, 0.0])
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    n = poses.shape[0]
    v1, e1 = _reading_errors(jax.random.split(k1, n), LOS_TAG, tag_axis, poses, 0.0)
    v2, e2 = _reading_errors(jax.random.split(k2, n), LOS_TAG, tag_axis, poses, 0.0)
    both = np.asarray(v1 & v2)
    assert both.mean() > 0.8
    assert spearmanr(np.asarray(e1)[both], np.asarray(e2)[both])[0] >= 0.98
    rhos = []
    for shift in (0.1, 0.6):
        v3, e3 = _reading_errors(jax.random.split(k2, n), LOS_TAG, tag_axis,
                                 poses + jnp.array([shift, 0.0, 0.0]), 0.0)
        ok = np.asarray(v1 & v3)
        rhos.append(spearmanr(np.asarray(e1)[ok], np.asarray(e3)[ok])[0])
    assert rhos[0] > rhos[1]


def test_the_correlation_benchmark_on_a_shipped_bank_pairs_poses_and_centres_per_scene():
    """benchmarks/rf_correlation.py's case on 6 scenes of the shipped NLOS one-pile bank: the
    same pose with a fresh key gives ρ ≥ 0.98, 60 cm away less, the bias is positive; its
    per-scene centring matches a loop over the scenes."""
    import importlib.util
    from pathlib import Path

    from envs.scenes.banks import load_bank
    from rfusion_jax.config import load_config
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("rf_correlation",
                                                  root / "benchmarks" / "rf_correlation.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rng = np.random.default_rng(0)
    err, scene = rng.normal(size=40), rng.integers(0, 5, 40)
    ref = err.copy()
    for j in np.unique(scene):
        ref[scene == j] -= err[scene == j].mean()
    np.testing.assert_allclose(bench._centred(err, scene), ref, atol=1e-12)
    cfg = load_config(root / "configs" / "default.yaml", bench.OVERRIDES)
    bank = load_bank(root / "data/eval_nlos_one_pile.npz")
    case, errors, clear = bench.category_case(cfg, bank, 6, 40, [0.0, 0.6], seed=0)
    same, far = case["correlation"]
    assert same["pairs"] > 60 and far["pairs"] > 30 and errors.size == case["errors"]["readings"]
    assert clear.shape == errors.shape and clear.mean() == pytest.approx(
        case["line_of_sight_fraction"], abs=1e-3)
    assert same["rho"] >= 0.98 and far["rho"] < same["rho"] and case["errors"]["median_cm"] > 0


def test_nlos_readings_are_longer_than_los(poses):
    """Under two items the direct path is delayed by their chords: a positive bias. (The tails
    are compared on the shipped banks by benchmarks/fit_multipath.py, not on one pile.)"""
    tag_axis = jnp.array([1.0, 0.0, 0.0])
    keys = jax.random.split(jax.random.PRNGKey(1), poses.shape[0])
    v_los, e_los = _reading_errors(keys, LOS_TAG, tag_axis, poses, 0.0)
    v_nlos, e_nlos = _reading_errors(keys, NLOS_TAG, tag_axis, poses, 0.0)
    los, nlos = np.asarray(e_los)[np.asarray(v_los)], np.asarray(e_nlos)[np.asarray(v_nlos)]
    assert np.median(nlos) > np.median(los) + 0.03 and np.median(nlos) > 0


def test_cross_polarized_tags_rarely_read_without_rotation(poses):
    """A tag across the antennas' polarization, antennas over the pile (within 25 cm of the
    tag laterally; from the reach box's far corners the line of sight tilts enough to couple:
    6.8% valid over the whole box)."""
    keys = jax.random.split(jax.random.PRNGKey(2), poses.shape[0])
    valid, _ = _reading_errors(keys, LOS_TAG, jnp.array([0.0, 1.0, 0.0]), poses, 0.0)
    over = np.hypot(*(np.asarray(poses)[:, :2] - np.asarray(LOS_TAG)[:2]).T) < 0.25
    assert over.sum() > 100 and np.asarray(valid)[over].mean() < 0.05


# --- 6: transformations, traces and a numpy reference of the estimator ---------------------------

def _numpy_estimate(freqs, h, valid, ch):
    """The estimator of rfusion_jax/tof.py in float64 numpy, step for step."""
    f, w = np.asarray(freqs, np.float64), np.asarray(valid, np.float64)
    h = np.where(valid, h, 0).astype(np.complex128)
    om = 2 * np.pi * f / C
    a = lambda d: np.exp(-1j * om * d)  # noqa: E731
    span = np.ptp(f[valid]) if valid.sum() else 0.0
    res_ = C / max(span, 1.0)
    step, top = 0.25 * res_, ch.max_round_trip
    grid = ch.max_round_trip / (ch.candidates - 1) * np.arange(ch.candidates)
    mf = np.exp(1j * om[None] * grid[:, None])

    def newton(r, d):
        for _ in range(2):
            z = r * np.exp(1j * om * d)
            s0, s1, s2 = z.sum(), (1j * om * z).sum(), (-(om**2) * z).sum()
            g1, g2 = 2 * np.real(np.conj(s0) * s1), 2 * np.real(np.conj(s1) * s1 + np.conj(s0) * s2)
            st = -g1 / g2 if g2 < 0 else np.sign(g1) * step
            d = np.clip(d + np.clip(st, -step, step), 0, top)
        return d

    def amps(dl, keep2):
        m = np.array([1.0, float(keep2)])
        A = np.stack([a(dl[0]), a(dl[1])]) * m[:, None]
        G = np.conj(A) @ (A * w).T + 1e-4 * w.sum() * np.eye(2)
        return np.linalg.solve(G, np.conj(A) @ (w * h)) * m

    d1 = newton(w * h, grid[np.argmax(np.abs(mf @ (w * h)))])
    a1 = np.sum(w * h * np.exp(1j * om * d1)) / max(w.sum(), 1)
    r1 = w * (h - a1 * a(d1))
    dl = np.array([d1, newton(r1, grid[np.argmax(np.abs(mf @ r1))])])
    al = amps(dl, abs(dl[1] - dl[0]) >= ch.min_separation * res_)
    for _ in range(ch.refine_rounds):
        for i in range(2):
            dl[i] = newton(w * (h - al[1 - i] * a(dl[1 - i])), dl[i])
            al = amps(dl, abs(dl[1] - dl[0]) >= ch.min_separation * res_)
    res = w * (h - al[0] * a(dl[0]) - al[1] * a(dl[1]))
    noise = np.sqrt(np.sum(np.abs(res) ** 2) / max(w.sum() - 3, 1))
    if abs(al[1]) <= 3 * noise / np.sqrt(max(w.sum(), 1)):
        dl[0] = newton(w * h, dl[0])
        al = amps(dl, False)
    strong = np.abs(al) >= ch.first_path_fraction * np.abs(al).max()
    return dl[strong].min()


def test_estimator_transformations_agree_and_match_numpy():
    rng = np.random.default_rng(6)
    n = 64
    d = np.stack([rng.uniform(0.3, 2.0, n), rng.uniform(0.5, 3.5, n)], axis=1)
    amp = np.stack([np.ones(n), 0.6 * np.exp(2j * np.pi * rng.uniform(size=n))], axis=1)
    h = (_paths(d, amp) + _noise(rng, n, 300.0)).astype(np.complex64)
    valid = rng.uniform(size=(n, K)) < 0.9
    valid[:, :3] = True
    f32 = jnp.asarray(FREQS, jnp.float32)

    @chex.assert_max_traces(n=1)
    def one(hh, vv):
        return estimate_round_trip(f32, hh, vv, CH).round_trip

    jitted = jax.jit(one)
    batch = np.asarray(jax.vmap(lambda a, b: estimate_round_trip(f32, a, b, CH).round_trip)(
        h, valid))
    for i in range(4):
        assert float(jitted(h[i], valid[i])) == pytest.approx(float(batch[i]), abs=1e-5)
        plain = estimate_round_trip(f32, jnp.asarray(h[i]), jnp.asarray(valid[i]), CH)
        assert float(plain.round_trip) == pytest.approx(float(batch[i]), abs=1e-5)
    ref = np.array([_numpy_estimate(np.asarray(f32), h[i], valid[i], CH) for i in range(n)])
    np.testing.assert_allclose(batch, ref, atol=1e-4)


def test_position_bound_matches_numpy_fisher_information():
    rng = np.random.default_rng(7)
    tag = rng.uniform(-0.2, 0.2, 3) * [1, 1, 0.5] + [0, 0, 0.1]
    tx = rng.uniform([-0.3, -0.4, 0.3], [0.3, 0.4, 0.5], (6, 3))
    rx = tx - [0.08, 0, 0]
    sigma = rng.uniform(0.01, 0.03, 6)
    valid = np.array([1, 1, 1, 1, 1, 0], bool)
    u = (tag - tx) / np.linalg.norm(tag - tx, axis=1, keepdims=True) + \
        (tag - rx) / np.linalg.norm(tag - rx, axis=1, keepdims=True)
    fisher = (u[valid] / sigma[valid, None] ** 2).T @ u[valid]
    ref = np.sqrt(np.diag(np.linalg.inv(fisher)))
    got = crlb_position(*(jnp.asarray(x, jnp.float32) for x in (tag, tx, rx, sigma)),
                        jnp.asarray(valid))
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-3)


def test_the_retrieval_simulation_refuses_the_channel_model_by_name():
    """Retrieval ranges with the Gaussian model only: `rf.model: channel` stops at construction
    with the key and its value, not at the first re-range deep inside a jitted step."""
    from envs.retrieval import RetrievalEnv
    from rfusion_jax.config import ConfigError

    with pytest.raises(ConfigError, match="'rf.model' = 'channel'"):
        RetrievalEnv(CFG)
