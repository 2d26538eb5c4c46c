"""The wideband backscatter channel of one reading, and a reading taken from it (`rf.model:
channel`, issue 17; §3 Step 1, §4.3, §6.1).

Per hop f_k (§6.1: 950-1200 MHz in 27 MHz steps), the round-trip channel is the product of the
two one-way channels (the "two-way pinhole" channel of backscatter; Arnitz, Muehlmann and
Witrisal, IEEE TAP 2012), times the tag's own delay b, plus thermal noise:

    h_k = exp(-j ω_k b) · H_tx(f_k) · H_rx(f_k) + n_k,    ω_k = 2π f_k / c,

each one-way channel a sum of paths A_i exp(-j ω_k L_i) (`one_way_channel`):
- the direct path: amplitude √(coupling) · ref / L (the tag's dipole pattern and polarization
  match, `rf.polarization_coupling`, and spreading, normalized so that a lone direct path has
  today's `rf.snr_db`), times the transmission of the first Fresnel zone through the items
  (`fresnel_transmission`: each item's chord adds (n − 1)ℓ of delay and e^{−αℓ} of loss,
  averaged over lines that sample the first Fresnel zone);
- the table's image path (the tag mirrored in z = 0, the table's slab reflection coefficient
  `slab_reflection`), where its specular point lies on the table;
- `channel.scatterers` single-bounce paths via the centres of the items nearest the tag, with
  complex gains fixed per scene and slot (`scatterer_gains`, a hash of the slot's pose, never a
  per-reading draw), scaled by the one fitted `channel.multipath_scale`.
The per-task tag delay b is a hash of the tag's position (tags detune on what they sit on).
`channel_reading` adds the noise (`sweep`: per sample at snr_ref_db, less by the integration
gain of a hop's channel estimate), applies the §6.1 sweep rule (hops below
`rf.snr_threshold_db` are discarded; a sweep with more than `channel.max_low_hops` low hops is
repeated up to `channel.sweep_retries` times, with fresh noise) and estimates the round trip
with `rfusion_jax.tof.estimate_round_trip`, the function the radios use.

Items' materials arrive as a per-slot (M, 2) array of (refractive index n, attenuation α Np/m)
built by the caller (`envs.scenes.library.slot_materials`), so that this layer knows no item.
`sample_reading` takes a reading under either model (`rf.model`).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.camera import slot_chords
from rfusion_jax.config import ChannelConfig, RFConfig
from rfusion_jax.rf import polarization_coupling, round_trip_distance, safe_norm, sample_range
from rfusion_jax.tof import C, estimate_round_trip, hop_frequencies
from rfusion_jax.types import RangeReading, Scene

_EPS = 1e-12
_MIRROR = (1.0, 1.0, -1.0)  # the image in the table plane z = 0 (no device array at import)
_SEED = 17  # of the per-scene hashes (issue 17)
# The last 3 mm of the direct path before the tag are the tag's own mounting, not a crossing of
# its item: `envs.scenes.tags.surface_tag` sets a tag 1 mm inside its item (for the camera's
# occlusion test), i.e. up to 3 mm of path at incidences up to 70°. Counted as a chord, that
# inset alone cost a tag facing the antenna on a metal item (α = 1000 Np/m) a factor e^{-1}
# per way; a tag on the item's far side still sees the whole crossing, less 3 mm.
TAG_SKIN = 0.003  # m


def _hash_key(values: jax.Array, salt: int) -> jax.Array:
    """A PRNG key that is a function of the bits of `values` (float32, any shape) and `salt`
    (an FNV-1a mix of the bits, then one `fold_in`): the same scene always draws the same
    gains, whatever key a reading gets."""
    bits = jax.lax.bitcast_convert_type(jnp.asarray(values, jnp.float32).ravel(), jnp.uint32)
    mixed = jnp.uint32(2166136261) ^ jnp.asarray(salt, jnp.uint32)
    for k in range(bits.shape[0]):
        mixed = (mixed ^ bits[k]) * jnp.uint32(16777619)
    return jax.random.fold_in(jax.random.PRNGKey(_SEED), mixed)


def tag_delay(tag: jax.Array, ch: ChannelConfig) -> jax.Array:
    """() m: the tag's phase delay b, N(0, tag_delay_std²) drawn from the tag's position."""
    return ch.tag_delay_std * jax.random.normal(_hash_key(tag, 0))


def scatterer_gains(scene: Scene, tag: jax.Array, count: int):
    """(positions (J, 3), complex gains (J,), ok (J,)): the `count` active slots nearest `tag`,
    each with a unit-power circular Gaussian gain hashed from its pose and slot index."""
    dist = jnp.where(scene.active, safe_norm(scene.pos - tag), jnp.inf)
    _, idx = jax.lax.top_k(-dist, count)
    keys = jax.vmap(lambda pos, rot, i: _hash_key(jnp.concatenate([pos, rot.ravel()]), i + 1))(
        scene.pos[idx], scene.rot[idx], idx)
    g = jax.vmap(lambda k: jax.random.normal(k, (2,)))(keys) / jnp.sqrt(2.0)
    return scene.pos[idx], g[:, 0] + 1j * g[:, 1], jnp.isfinite(dist[idx])


def slab_reflection(freqs: jax.Array, index: float, thickness: float) -> jax.Array:
    """(K,) complex normal-incidence reflection coefficient of a lossless slab:
    Γ = r (1 − e^{−2jδ}) / (1 − r² e^{−2jδ}), r = (1 − n) / (1 + n), δ = 2π f n t / c."""
    r = (1.0 - index) / (1.0 + index)
    e = jnp.exp(-2j * (2.0 * jnp.pi / C) * freqs * index * thickness)
    return r * (1.0 - e) / (1.0 - r**2 * e)


def _fresnel_offsets(a: jax.Array, p: jax.Array, centres: jax.Array, wavelength: float):
    """(M, 5, 3): for each slot, the offsets of five lines parallel to a → p that sample the
    first Fresnel zone at the slot's projection on it: the line itself and four at r_F / √2
    along two normals (an equal-area sampling of the zone's disc),
    r_F = √(λ d₁ d₂ / (d₁ + d₂)). The zone is a far-field notion: where the slot projects within
    λ/2π of either end (the reactive near field, where the item a tag sits on detunes it rather
    than shadowing it), only the line itself is sampled."""
    length = jnp.maximum(safe_norm(p - a), _EPS)
    u = (p - a) / length
    t = jnp.clip((centres - a) @ u / length, 0.0, 1.0)
    near = jnp.minimum(t, 1.0 - t) * length < wavelength / (2.0 * jnp.pi)
    rho = jnp.where(near, 0.0, jnp.sqrt(wavelength * t * (1.0 - t) * length / 2.0))
    helper = jnp.where(jnp.abs(u[2]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0,
                                                                                   0.0]))
    e1 = jnp.cross(u, helper)
    e1 = e1 / jnp.maximum(safe_norm(e1), _EPS)
    e2 = jnp.cross(u, e1)
    normals = jnp.stack([jnp.zeros(3), e1, -e1, e2, -e2])                    # (5, 3)
    return rho[:, None, None] * normals[None]


def fresnel_chords(a: jax.Array, p: jax.Array, scene: Scene, wavelength) -> jax.Array:
    """(M, 5) m: each slot's chord along the five lines that sample the first Fresnel zone of
    the direct path a → p (`_fresnel_offsets`), each line ending `TAG_SKIN` short of the tag."""
    offsets = _fresnel_offsets(a, p, scene.pos, wavelength)                  # (M, 5, 3)
    end = p - TAG_SKIN * (p - a) / jnp.maximum(safe_norm(p - a), _EPS)
    return jax.vmap(lambda o: slot_chords(scene, a + o, end + o), in_axes=1, out_axes=1)(
        offsets)


def line_of_sight(p: jax.Array, tx: jax.Array, rx: jax.Array, scene: Scene,
                  ch: ChannelConfig) -> jax.Array:
    """() bool: a reading of the tag at `p` is line of sight: the first Fresnel zone (at the
    hops' mean frequency) of neither direct path, tx → p and rx → p, crosses an item, so that
    `fresnel_transmission` is 1 at every hop both ways."""
    wavelength = C / float(np.mean(hop_frequencies(ch)))
    return jnp.all(jnp.stack([fresnel_chords(a, p, scene, wavelength) for a in (tx, rx)])
                   <= 0.0)


def fresnel_transmission(freqs: jax.Array, a: jax.Array, p: jax.Array, scene: Scene,
                         material: jax.Array) -> jax.Array:
    """(K,) complex transmission of the direct path a → p through the scene's items: per slot,
    the mean over the zone's five sample lines (`fresnel_chords`) of
    exp(−(α + j ω (n − 1)) ℓ), ℓ the line's chord through the slot; the product over slots. An
    item narrower than the zone (a soda can against 9-17 cm) blocks only some lines."""
    chords = fresnel_chords(a, p, scene, C / jnp.mean(freqs))                # (M, 5)
    index, loss = material[:, 0], material[:, 1]
    gamma = loss[None, :] + 1j * (2.0 * jnp.pi / C) * freqs[:, None] * (index[None, :] - 1.0)
    tau = jnp.mean(jnp.exp(-gamma[:, :, None] * chords[None]), axis=-1)      # (K, M)
    return jnp.prod(tau, axis=-1)


def one_way_channel(freqs: jax.Array, a: jax.Array, antenna_axis: jax.Array, p: jax.Array,
                    tag_axis: jax.Array, scene: Scene, material: jax.Array, scatter,
                    rf: RFConfig, ch: ChannelConfig) -> jax.Array:
    """(K,) complex one-way channel between the antenna at `a` and the tag at `p`: the direct
    path, the table's image and the scatterers (module docstring), in units where a
    co-polarized direct path at `rf.ref_distance` has amplitude 1."""
    def pol(q, axis):
        return jnp.sqrt(jnp.maximum(polarization_coupling(q, a, axis, antenna_axis),
                                    rf.coupling_floor))

    def path(amp, length):
        return amp * rf.ref_distance / jnp.maximum(length, _EPS) * jnp.exp(
            -1j * (2.0 * jnp.pi / C) * freqs * length)

    direct_len = safe_norm(p - a)
    h = path(pol(p, tag_axis), direct_len) * fresnel_transmission(freqs, a, p, scene, material)
    mirror = jnp.asarray(_MIRROR)
    image = p * mirror
    spec = a + a[2] / jnp.maximum(a[2] - image[2], _EPS) * (image - a)   # where it meets z = 0
    half = scene.table_half
    on_table = (scene.table_active & (a[2] > 0) & (p[2] >= 0)
                & ((half[0] <= 0) | (jnp.abs(spec[0]) <= half[0]))
                & ((half[1] <= 0) | (jnp.abs(spec[1]) <= half[1])))
    gamma = slab_reflection(freqs, ch.table_index, ch.table_thickness)
    h = h + jnp.where(on_table, ch.multipath_scale * gamma * path(pol(image, tag_axis * mirror),
                                             safe_norm(image - a)), 0.0)
    s_pos, s_gain, s_ok = scatter
    s_len = safe_norm(s_pos - a) + safe_norm(p - s_pos)                       # (J,)
    s_pol = jax.vmap(lambda s: jnp.sqrt(jnp.maximum(polarization_coupling(
        p, s, tag_axis, antenna_axis), rf.coupling_floor)))(s_pos)
    s_amp = jnp.where(s_ok, ch.multipath_scale * s_gain * s_pol, 0.0)
    return h + jnp.sum(jax.vmap(path)(s_amp, s_len), axis=0)


def round_trip_channel(p: jax.Array, tx: jax.Array, rx: jax.Array, tag_axis: jax.Array,
                       antenna_axis: jax.Array, scene: Scene, material: jax.Array,
                       rf: RFConfig, ch: ChannelConfig) -> tuple[jax.Array, jax.Array]:
    """(freqs (K,) Hz, noiseless round-trip channel (K,) complex):
    exp(−j ω b) H_tx H_rx of the module docstring, at the hops of `ch`."""
    freqs = jnp.asarray(hop_frequencies(ch), jnp.float32)
    scatter = scatterer_gains(scene, p, min(ch.scatterers, scene.pos.shape[0]))
    h_tx, h_rx = jax.vmap(lambda a: one_way_channel(freqs, a, antenna_axis, p, tag_axis, scene,
                                                    material, scatter, rf, ch))(jnp.stack([tx, rx]))
    delay = jnp.exp(-1j * (2.0 * jnp.pi / C) * freqs * tag_delay(p, ch))
    return freqs, delay * h_tx * h_rx


def sweep(key: jax.Array, channel: jax.Array, rf: RFConfig, ch: ChannelConfig):
    """(measured channel (K,), hops kept (K,) bool, per-hop SNR (K,) dB) of the §6.1 sweep.

    The per-sample noise has power σ² = 10^(−snr_ref_db / 10) (a co-polarized direct path at
    ref_distance has |h| = 1); each hop's channel estimate averages many samples, so its error
    has power σ² / 10^(integration_db / 10). A hop whose estimated per-sample SNR
    |ĥ_k|² / σ² is below snr_threshold_db is discarded, and a sweep with more than
    max_low_hops low hops repeated (fresh noise) up to sweep_retries times, the first
    acceptable (else the last) kept."""
    tries = ch.sweep_retries + 1
    sigma = 10.0 ** (-rf.snr_ref_db / 20.0)
    sigma_est = sigma * 10.0 ** (-ch.integration_db / 20.0)
    n = jax.random.normal(key, (tries, 2) + channel.shape) * (sigma_est / jnp.sqrt(2.0))
    measured = channel[None] + n[:, 0] + 1j * n[:, 1]                         # (R, K)
    snr = 10.0 * jnp.log10(jnp.maximum(jnp.abs(measured) ** 2, _EPS) / sigma**2)
    good = snr >= rf.snr_threshold_db
    accept = jnp.sum(~good, axis=-1) <= ch.max_low_hops
    pick = jnp.where(jnp.any(accept), jnp.argmax(accept), tries - 1)
    return measured[pick], good[pick], snr[pick]


def channel_reading(key: jax.Array, p: jax.Array, tx: jax.Array, rx: jax.Array,
                    tag_axis: jax.Array, antenna_axis: jax.Array, scene: Scene,
                    material: jax.Array, rf: RFConfig, ch: ChannelConfig) -> RangeReading:
    """A reading under the channel model: `round_trip_channel`, `sweep`, then
    `tof.estimate_round_trip` over the kept hops. Valid where at least `ch.min_hops` hops
    were kept and the estimate lies in (0, ch.max_round_trip]; snr_db is the noiseless
    channel's mean power over the hops (today's `rf.snr_db` for a lone direct path)."""
    chex.assert_shape([p, tx, rx, tag_axis, antenna_axis], (3,))
    freqs, clean = round_trip_channel(p, tx, rx, tag_axis, antenna_axis, scene, material, rf, ch)
    measured, good, _ = sweep(key, clean, rf, ch)
    est = estimate_round_trip(freqs, measured, good, ch)
    snr = rf.snr_ref_db + 10.0 * jnp.log10(jnp.maximum(jnp.mean(jnp.abs(clean) ** 2), _EPS))
    finite = jnp.isfinite(est.round_trip) & jnp.isfinite(snr)
    valid = (finite & est.ok & (jnp.sum(good) >= ch.min_hops) & (est.round_trip > 0)
             & (est.round_trip <= ch.max_round_trip))
    return RangeReading(round_trip=jnp.where(valid, est.round_trip, 0.0),
                        snr_db=jnp.where(finite, snr, 0.0), valid=valid)


def sample_reading(key: jax.Array, p: jax.Array, tx: jax.Array, rx: jax.Array,
                   tag_axis: jax.Array, antenna_axis: jax.Array, scene: Scene | None,
                   material: jax.Array | None, rf: RFConfig, ch: ChannelConfig
                   ) -> RangeReading:
    """A reading under `rf.model` (static): `rf.sample_range` (gaussian, the paper's simulator)
    or `channel_reading` (channel; needs the scene and its per-slot materials)."""
    if rf.model == "gaussian":
        return sample_range(key, p, tx, rx, tag_axis, antenna_axis, rf)
    if scene is None or material is None:
        raise ValueError("rf.model = 'channel' needs the scene and its per-slot materials "
                         "(Task.material, envs.scenes.library.slot_materials)")
    return channel_reading(key, p, tx, rx, tag_axis, antenna_axis, scene, material, rf, ch)


def round_trip_error(reading: RangeReading, p: jax.Array, tx: jax.Array,
                     rx: jax.Array) -> jax.Array:
    """() m: the reading's round trip minus the true ‖p − tx‖ + ‖p − rx‖ (nan if invalid)."""
    return jnp.where(reading.valid, reading.round_trip - round_trip_distance(p, tx, rx), jnp.nan)
