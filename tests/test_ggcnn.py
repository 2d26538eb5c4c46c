"""GG-CNN: the published architecture, its transposed convolutions against flax and a float64
scatter, post-processing against scipy, peaks, weights files, and `rfusion train-grasp`'s
loop end to end (files, exact resume, refusals)."""

import json
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from agents.checkpoint import CheckpointError, read_header, save
from agents.evaluation.retrieval import first_scenes
from agents.grasping.ggcnn import (
    GGCNN,
    MAPS,
    TransposedConv,
    gaussian_blur,
    load_ggcnn,
    normalize_depth,
    post_process,
    save_ggcnn,
    select_peak,
)
from agents.grasping.train import CHECKPOINT, WEIGHTS, run_grasp_training
from envs.scenes.banks import load_bank, save_bank
from rfusion_jax.config import config_from_dict

ROOT = Path(__file__).resolve().parents[1]


def _reference_param_count(filters=(32, 16, 8), kernels=(9, 5, 3)) -> int:
    """The published layer list, counted by hand: encoder, mirrored decoder, four 2x2 heads."""
    n, c = 0, 1
    for f, k in zip(filters, kernels):
        n, c = n + k * k * c * f + f, f
    for f, k in zip(filters[::-1], kernels[::-1]):
        n, c = n + k * k * c * f + f, f
    return n + 4 * (2 * 2 * c + 1)


def _random_params(network, seed=0):
    """Parameters of the network's shapes drawn by numpy (no compiled initializer)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(network.init, jax.random.PRNGKey(0), jnp.zeros((1, 12, 12, 1)))
    return jax.tree.map(lambda x: (0.1 * rng.normal(size=x.shape)).astype(x.dtype), shapes)


def test_ggcnn_has_the_published_62k_parameters_and_full_size_maps():
    network = GGCNN()
    params = _random_params(network)
    count = sum(x.size for x in jax.tree.leaves(params))
    assert count == _reference_param_count() and 60_000 < count < 64_000
    shapes = jax.eval_shape(network.apply, params, jnp.zeros((3, 96, 120, 1)))
    assert {k: v.shape for k, v in shapes.items()} == {k: (3, 96, 120) for k in MAPS}
    out = jax.jit(network.apply)(params, jnp.full((2, 48, 48, 1), 0.4))
    assert all(v.shape == (2, 48, 48) and np.isfinite(v).all() for v in out.values())


def test_ggcnn_refuses_an_input_its_strides_cannot_mirror():
    network = GGCNN()
    params = _random_params(network)
    with pytest.raises(ValueError, match="multiples of 12"):
        jax.eval_shape(network.apply, params, jnp.zeros((1, 100, 100, 1)))


def _scatter_transpose_conv(x, w, b, s):
    """float64 reference: y[s i + pad - j] += x[i] w[j] (lax.conv_transpose 'SAME', kernel not
    flipped), per axis, with pad = the SAME rule's leading pad."""
    k = w.shape[0]
    pad = k - 1 if s > k - 1 else int(np.ceil((k + s - 2) / 2))
    n, h, wd, _ = x.shape
    y = np.zeros((n, h * s, wd * s, w.shape[3]))
    for i in range(h):
        for j in range(wd):
            for a in range(k):
                for c in range(k):
                    oi, oj = s * i + pad - a, s * j + pad - c
                    if 0 <= oi < h * s and 0 <= oj < wd * s:
                        y[:, oi, oj] += x[:, i, j] @ w[a, c]
    return y + b


@pytest.mark.parametrize("k,s,seed", [(3, 2, 0), (5, 2, 1), (9, 3, 2), (4, 2, 3), (2, 3, 4)])
def test_transposed_conv_matches_flax_and_a_float64_scatter(k, s, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(2, 5, 4, 3)).astype(np.float32)
    ours = TransposedConv(6, k, s)
    params = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32),
                          jax.eval_shape(ours.init, jax.random.PRNGKey(0), x))
    got = np.asarray(jax.jit(ours.apply)(params, x))
    flax_out = jax.jit(nn.ConvTranspose(6, (k, k), (s, s), padding="SAME").apply)(params, x)
    np.testing.assert_allclose(got, flax_out, atol=1e-4)
    ref = _scatter_transpose_conv(x.astype(np.float64), np.asarray(params["params"]["kernel"],
                                  np.float64), np.asarray(params["params"]["bias"]), s)
    np.testing.assert_allclose(got, ref, atol=1e-4)


@pytest.mark.parametrize("sigma", [0.7, 1.0, 2.0, 3.3])
def test_gaussian_blur_matches_scipy_nearest(sigma):
    img = np.random.default_rng(int(sigma * 10)).random((24, 31)).astype(np.float32)
    want = ndimage.gaussian_filter(img.astype(np.float64), sigma, mode="nearest", truncate=4.0)
    np.testing.assert_allclose(gaussian_blur(jnp.asarray(img), sigma), want, atol=1e-5)


def test_post_process_halves_the_double_angle_and_clips_quality():
    rng = np.random.default_rng(0)
    theta = rng.uniform(-np.pi / 2, np.pi / 2, (12, 12))
    maps = {"quality": jnp.asarray(rng.uniform(-0.5, 1.5, (12, 12)), jnp.float32),
            "cos": jnp.asarray(np.cos(2 * theta), jnp.float32),
            "sin": jnp.asarray(np.sin(2 * theta), jnp.float32),
            "width": jnp.asarray(rng.uniform(-0.2, 1.0, (12, 12)), jnp.float32)}
    out = post_process(maps, 0.0)
    d = (np.asarray(out["angle"]) - theta) % np.pi
    assert np.all(np.minimum(d, np.pi - d) < 1e-5)
    q = np.asarray(out["quality"])
    assert q.min() >= 0 and q.max() <= 1 and np.asarray(out["width"]).min() >= 0
    smooth = post_process(maps, 2.0)["quality"]
    np.testing.assert_allclose(smooth, np.clip(ndimage.gaussian_filter(
        np.asarray(maps["quality"], np.float64), 2.0, mode="nearest"), 0, 1), atol=1e-5)


@pytest.mark.parametrize("seed", range(4))
def test_select_peak_is_the_masked_argmax(seed):
    rng = np.random.default_rng(seed)
    q = rng.random((10, 14)).astype(np.float32)
    q[rng.random(q.shape) < 0.1] = np.nan
    mask = rng.random(q.shape) < 0.3
    index, found = select_peak(jnp.asarray(q), jnp.asarray(mask))
    ok = mask & np.isfinite(q)
    assert bool(found) and int(index) == int(np.argmax(np.where(ok, q, -np.inf)))
    _, found = select_peak(jnp.asarray(q), jnp.zeros_like(mask))
    assert not bool(found)


def test_normalize_depth_centres_valid_pixels_on_their_mean():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.2, 0.5, (1, 12, 12, 1)).astype(np.float32)
    depth[0, :3] = 0.0
    depth[0, 5, 5] = np.nan
    valid = np.isfinite(depth) & (depth > 0)
    want = np.where(valid, np.clip(depth - depth[valid].astype(np.float64).mean(), -1, 1), 0)
    np.testing.assert_allclose(normalize_depth(jnp.asarray(depth)), want, atol=1e-6)


def test_weights_round_trip_and_refuse_corrupt_or_mismatched_files(tmp_path):
    cfg = config_from_dict({})
    network = GGCNN()
    params = _random_params(network, 3)
    path = save_ggcnn(tmp_path / "g.msgpack", params, cfg, {"step": 7})
    net2, params2, header = load_ggcnn(path, cfg)
    assert net2 == network and header["step"] == 7 and header["crop_size"] == 96
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params2)):
        np.testing.assert_array_equal(a, b)

    blob = path.read_bytes()
    (tmp_path / "cut.msgpack").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_ggcnn(tmp_path / "cut.msgpack")
    with pytest.raises(CheckpointError, match="crop_fov_deg"):
        load_ggcnn(path, config_from_dict({}, ["grasp.crop_fov_deg=50.0"]))
    save(tmp_path / "other.msgpack", {"params": params}, {"kind": "dqn-policy"})
    with pytest.raises(CheckpointError, match="'kind'"):
        load_ggcnn(tmp_path / "other.msgpack")
    save_ggcnn(tmp_path / "small.msgpack", _random_params(GGCNN(filters=(16, 8, 4))), cfg)
    with pytest.raises(CheckpointError, match="shape"):
        load_ggcnn(tmp_path / "small.msgpack")


class _Killed(Exception):
    pass


def test_grasp_training_writes_its_files_resumes_exactly_and_refuses_to_overwrite(tmp_path):
    """A tiny run of the real loop (training bank crops, target-bank crops, validation on three
    held-out scenes): every checkpoint writes a metrics line and loadable weights; a run killed
    after its first checkpoint and resumed ends bit for bit where the uninterrupted run ends."""
    bank = first_scenes(load_bank(ROOT / "data" / "eval_los_scattered.npz"), 3)
    save_bank(bank, tmp_path / "val" / "eval_los_scattered.npz")
    tiny = [f"grasp_train.val_banks={tmp_path}/val/*.npz", "grasp_train.train_crops=6",
            "grasp_train.target_crops=2", "grasp_train.batch_size=2",
            "grasp_train.patch_size=48", "grasp_train.log_interval=1",
            "grasp_train.checkpoint_interval=2"]
    cfg = config_from_dict({}, [*tiny, "grasp_train.steps=4"])
    full = run_grasp_training(cfg, tmp_path / "full")
    assert full["step"] == 4 and full["val_crops"] == 3 and np.isfinite(full["val_loss"])
    metrics = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    lines = [json.loads(x) for x in metrics]
    assert [r["step"] for r in lines] == [2, 4]
    with pytest.raises(FileExistsError, match="--resume"):
        run_grasp_training(cfg, tmp_path / "full")

    def kill(record):
        if record["step"] == 2 and "val_loss" in record:
            raise _Killed
    with pytest.raises(_Killed):
        run_grasp_training(cfg, tmp_path / "cut", on_progress=kill)
    _, _, header = load_ggcnn(tmp_path / "cut" / WEIGHTS, cfg)
    assert header["step"] == 2
    run_grasp_training(cfg, tmp_path / "cut", resume=True)
    _, want, _ = load_ggcnn(tmp_path / "full" / WEIGHTS, cfg)
    _, got, header = load_ggcnn(tmp_path / "cut" / WEIGHTS, cfg)
    assert header["step"] == 4
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
        np.testing.assert_array_equal(a, b)
    longer = config_from_dict({}, [*tiny, "grasp_train.steps=6"])
    with pytest.raises(CheckpointError):  # another config's checkpoint is not continued
        run_grasp_training(longer, tmp_path / "cut", resume=True)
    assert read_header(tmp_path / "cut" / CHECKPOINT)[0]["step"] == 4  # and is left as it was
