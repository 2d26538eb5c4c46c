"""GG-CNN, the generative grasping network of RFusion's grasp stage (§5, §6.3; [32]).

Morrison, Corke and Leitner (RSS 2018): a fully convolutional network that maps a depth image to
four maps of the same size, per pixel the grasp quality Q, the grasp angle as (cos 2θ, sin 2θ)
and the gripper opening W. Architecture as published: convolutions of 9, 5, 3 px with strides
3, 2, 2 and 32, 16, 8 filters, the mirrored transposed convolutions, and four 2 x 2 heads
(62,420 parameters). Post-processing as in the reference code: Gaussian smoothing of the maps,
then the peak of the quality map.

Conventions (ours): θ is the closing direction in the image, (du, dv) = (cos θ, sin θ) with u to
the right and v down; W is the opening in pixels divided by `grasp.max_width_px`. The input is
raw z-depth in metres; `normalize_depth` (inside the network) centres it on its valid mean.

Offers the flax module `GGCNN`, `init_ggcnn`, `save_ggcnn` and `load_ggcnn` (weights with a
checksummed JSON header), and the post-processing `post_process` (`gaussian_blur`) and
`select_peak`.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax.config import Config, config_hash, to_dict
from rfusion_jax.files import REPO_ROOT

GGCNN_KIND = "ggcnn"
MAPS = ("quality", "cos", "sin", "width")
SHIPPED = REPO_ROOT / "checkpoints" / "ggcnn.msgpack"


def _transpose_padding(k: int, s: int) -> int:
    """Leading pad of `lax.conv_transpose(..., 'SAME')` (and so of flax's ConvTranspose)."""
    return k - 1 if s > k - 1 else math.ceil((k + s - 2) / 2)


def _subpixel_taps(k: int, s: int) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Which tap of a k-tap, stride-s transposed convolution each (offset m, phase r) uses.

    Output o = s q + r collects x[q + m] w[s m + pad - r] over the m with 0 <= s m + pad - r < k:
    the transposed convolution is a stride-1 convolution of the input with these taps, giving
    s phases per axis (sub-pixel convolution), then a depth-to-space shuffle.
    """
    pad = _transpose_padding(k, s)
    ms = [m for r in range(s) for m in range(-k, k + 1) if 0 <= s * m + pad - r < k]
    m0, m1 = min(ms), max(ms)
    j = s * np.arange(m0, m1 + 1)[:, None] + pad - np.arange(s)[None, :]      # (M, s)
    ok = (j >= 0) & (j < k)
    return np.clip(j, 0, k - 1), ok, -m0, m1


class TransposedConv(nn.Module):
    """`nn.ConvTranspose(features, (k, k), (s, s), padding='SAME')`, same kernel and output,
    computed as a sub-pixel convolution: on a CPU the 9 x 9 stride-3 layer trains 16x faster
    than XLA's dilated form."""

    features: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, c = self.kernel, self.stride, self.features
        w = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], c))
        b = self.param("bias", nn.initializers.zeros, (c,))
        taps, ok, lo, hi = _subpixel_taps(k, s)
        m = taps.shape[0]
        sub = w[taps[:, :, None, None], taps[None, None]]                    # (M, s, M, s, I, O)
        sub = sub * (ok[:, :, None, None] & ok[None, None])[..., None, None]
        sub = sub.transpose(0, 2, 4, 1, 3, 5).reshape(m, m, x.shape[-1], s * s * c)
        y = jax.lax.conv_general_dilated(x, sub, (1, 1), ((lo, hi), (lo, hi)),
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"))
        n, h, wd, _ = y.shape
        y = y.reshape(n, h, wd, s, s, c).transpose(0, 1, 3, 2, 4, 5)
        return y.reshape(n, h * s, wd * s, c) + b


def normalize_depth(depth: jax.Array) -> jax.Array:
    """GG-CNN's input: depth minus its mean over valid pixels, clipped to [-1, 1] m; pixels
    without a return (0 or non-finite) read 0, the mean. depth (..., H, W, 1)."""
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, 0.0)
    count = jnp.maximum(jnp.sum(valid, axis=(-3, -2, -1), keepdims=True), 1)
    mean = jnp.sum(d, axis=(-3, -2, -1), keepdims=True) / count
    return jnp.where(valid, jnp.clip(d - mean, -1.0, 1.0), 0.0)


class GGCNN(nn.Module):
    """(B, H, W, 1) z-depth (m) -> {"quality", "cos", "sin", "width"}, each (B, H, W).

    H and W must be multiples of the strides' product (12). Outputs are linear, as published
    (trained by mean squared error against the label maps).
    """

    filters: tuple[int, int, int] = (32, 16, 8)
    kernels: tuple[int, int, int] = (9, 5, 3)
    strides: tuple[int, int, int] = (3, 2, 2)

    @nn.compact
    def __call__(self, depth: jax.Array) -> dict[str, jax.Array]:
        chex.assert_rank(depth, 4)
        scale = math.prod(self.strides)
        if depth.shape[1] % scale or depth.shape[2] % scale or depth.shape[3] != 1:
            raise ValueError(f"GGCNN input shape {depth.shape}: want (B, H, W, 1) with H and W "
                             f"multiples of {scale}")
        x = normalize_depth(depth)
        for f, k, s in zip(self.filters, self.kernels, self.strides):
            x = nn.relu(nn.Conv(f, (k, k), (s, s), padding="SAME")(x))
        # Mirrored decoder: filters 8, 16, 32 with kernels 3, 5, 9 and strides 2, 2, 3.
        for f, k, s in zip(self.filters[::-1], self.kernels[::-1], self.strides[::-1]):
            x = nn.relu(TransposedConv(f, k, s)(x))
        # 2 x 2 heads; SAME pads one pixel after, as the reference pads before its valid heads.
        return {name: nn.Conv(1, (2, 2), padding="SAME", name=name)(x)[..., 0] for name in MAPS}


def gaussian_kernel(sigma: float, truncate: float = 4.0) -> np.ndarray:
    """Normalized 1-D Gaussian taps out to `truncate` σ (scipy.ndimage / skimage's default)."""
    radius = int(truncate * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return (g / g.sum()).astype(np.float32)


def gaussian_blur(image: jax.Array, sigma: float) -> jax.Array:
    """Separable Gaussian smoothing of an (H, W) map, edges extended ('nearest', as
    skimage.filters.gaussian in the reference post-processing). sigma = 0 returns the map."""
    chex.assert_rank(image, 2)
    if sigma <= 0:
        return image
    g = jnp.asarray(gaussian_kernel(sigma))
    r = (g.shape[0] - 1) // 2
    padded = jnp.pad(image, r, mode="edge")
    rows = jax.vmap(lambda row: jnp.convolve(row, g, mode="valid"))(padded)
    return jax.vmap(lambda col: jnp.convolve(col, g, mode="valid"), 1, 1)(rows)


def post_process(maps: dict[str, jax.Array], sigma: float) -> dict[str, jax.Array]:
    """GG-CNN's post-processing of one image's maps (H, W): Gaussian smoothing (σ px) of the
    quality, of cos 2θ and sin 2θ, and of the width, then θ = atan2(sin 2θ, cos 2θ) / 2 in
    (-π/2, π/2]. Returns {"quality" in [0, 1], "angle" (rad), "width" >= 0 (scaled)}."""
    blur = lambda m: gaussian_blur(m, sigma)  # noqa: E731
    return {"quality": jnp.clip(blur(maps["quality"]), 0.0, 1.0),
            "angle": 0.5 * jnp.arctan2(blur(maps["sin"]), blur(maps["cos"])),
            "width": jnp.maximum(blur(maps["width"]), 0.0)}


def select_peak(quality: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The peak of the quality map among `mask`ed pixels (the reference's single best peak):
    (flat index into H*W, found). Non-finite qualities never win; found is False when no
    masked pixel has a finite quality (the index is then 0)."""
    chex.assert_equal_shape([quality, mask])
    ok = mask & jnp.isfinite(quality)
    score = jnp.where(ok, quality, -jnp.inf).reshape(-1)
    return jnp.argmax(score), jnp.any(ok)


# --- Weights files --------------------------------------------------------------------------

def _image_fields(cfg: Config) -> dict:
    """The grasp-config fields a network's weights are tied to (its input and output scale)."""
    g = cfg.grasp
    return {"crop_size": g.crop_size, "crop_fov_deg": g.crop_fov_deg,
            "max_width_px": g.max_width_px}


@functools.lru_cache(maxsize=4)
def _jitted_init(network: GGCNN):
    """`network.init`, jitted once per architecture (its compilation takes seconds on a CPU)."""
    return jax.jit(network.init)


def init_ggcnn(key: jax.Array, crop_size: int, network: GGCNN | None = None):
    """(network, params) of a freshly initialized GG-CNN for crops of `crop_size` px."""
    network = network or GGCNN()
    return network, _jitted_init(network)(key, jnp.zeros((1, crop_size, crop_size, 1)))


def save_ggcnn(path, params, cfg: Config, extra: dict | None = None) -> Path:
    """GG-CNN weights with a JSON header (architecture, image fields, the training config),
    written atomically by agents/checkpoint.py."""
    from agents.checkpoint import save
    net = GGCNN()
    header = {"kind": GGCNN_KIND, "filters": list(net.filters), "kernels": list(net.kernels),
              "strides": list(net.strides), **_image_fields(cfg), "config": to_dict(cfg),
              "config_hash": config_hash(cfg), **(extra or {})}
    return save(path, {"params": params}, header)


def load_ggcnn(path=SHIPPED, cfg: Config | None = None):
    """(network, params, header) of a GG-CNN weights file. Refuses a file that is corrupt, not a
    GG-CNN, of another architecture or, when `cfg` is given, made for another crop size, field
    of view or width scale than `cfg.grasp`'s, naming the field."""
    from agents.checkpoint import CheckpointError, read_header, restore
    header, state = read_header(path)
    if header.get("kind") != GGCNN_KIND:
        raise CheckpointError(f"{path}: header field 'kind' is {header.get('kind')!r}, "
                              f"expected {GGCNN_KIND!r}")
    try:
        network = GGCNN(*(tuple(int(v) for v in header[f])
                          for f in ("filters", "kernels", "strides")))
        crop = int(header["crop_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: header lacks a valid architecture ({e!r})") from None
    if network != GGCNN():
        raise CheckpointError(f"{path}: architecture {network} is not the published GG-CNN")
    expect = dict(kind=GGCNN_KIND, **(_image_fields(cfg) if cfg is not None else {}))
    shapes = jax.eval_shape(network.init, jax.random.PRNGKey(0),
                            jnp.zeros((1, crop, crop, 1)))
    template = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes)
    tree, header = restore(path, header, state, {"params": template}, expect=expect)
    return network, tree["params"], header
