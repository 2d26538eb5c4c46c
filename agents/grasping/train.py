"""`rfusion train-grasp`: GG-CNN trained with optax on simulated crops (agents/grasping/labels.py).

Training crops come from the training bank (each drawn (scene, object) gives a crop above its
tag with the augmentations of `render_crop`) and from the designated targets of
`grasp_train.target_banks` (buried targets under their covers, generated with seeds of their
own); validation crops are the grasping view above the tag of every designated target of the
held-out evaluation banks. The loss is GG-CNN's: the sum
of the mean squared errors of the four maps (the angle maps weighted 0 where any angle works).
Every `checkpoint_interval` steps: validation (loss, and the rectangle criterion: IoU > 0.25
and angle within 30°, for the best grasp of the whole crop and for the best grasp inside the RF
attention mask), a line of `metrics.jsonl`, `checkpoint.msgpack` (parameters, optimizer state,
step: `resume` continues exactly) and `ggcnn.msgpack` (the weights, `save_ggcnn`).

`run_grasp_training` runs it; its parts are `training_crops`, `validation_crops`
(`validation_banks`), `ggcnn_loss`, `make_step`, `predict`, `score` and `validate`.
"""

from __future__ import annotations

import functools
import glob
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from agents.checkpoint import CheckpointError, load, save
from agents.grasping.ggcnn import GGCNN, MAPS, init_ggcnn, post_process, save_ggcnn, select_peak
from agents.grasping.labels import CropSet, concat_crops, grasp_correct, render_crops
from agents.grasping.planner import attention_mask, grasp_intrinsics
from envs.scenes import load_bank
from rfusion_jax.config import Config, ConfigError, config_hash, to_dict
from rfusion_jax.files import repo_path

CHECKPOINT = "checkpoint.msgpack"
WEIGHTS = "ggcnn.msgpack"


def _banks(key: str, pattern: str) -> list:
    """The banks matching the glob `pattern` (config key `key`), sorted by path."""
    paths = sorted(glob.glob(str(repo_path(pattern))))
    if not paths:
        raise FileNotFoundError(f"{key} = {pattern!r} matches no file")
    return [load_bank(path) for path in paths]


def _target_tasks(banks: list):
    """A batched `envs.search.Task` over every designated target of `banks` (same slots)."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs),
                        *(bank.tasks(*bank.episodes()) for bank in banks))


def training_crops(cfg: Config, progress=None) -> CropSet:
    """`grasp_train.train_crops` augmented crops of (scene, object) pairs drawn uniformly from
    the training bank, and `grasp_train.target_crops` more above designated targets drawn
    uniformly from `grasp_train.target_banks` (buried targets: the top item in the view is the
    wide cover over them, rare in the training bank). A target bank that shares a category and
    seed with a validation bank (so its scenes) is refused."""
    t = cfg.grasp_train
    banks = _banks("grasp_train.target_banks", t.target_banks) if t.target_crops else []
    held_out = {(b.category, b.header["seed"]) for b in validation_banks(cfg)}
    for b in banks:
        if (b.category, b.header["seed"]) in held_out:
            raise ConfigError("grasp_train.target_banks", t.target_banks,
                              f"holds {b.category!r} seed {b.header['seed']}, the scenes of a "
                              f"validation bank ({t.val_banks})")
    rng = np.random.default_rng(t.seed)
    bank = load_bank(repo_path(t.bank), expect_category="train")
    scenes, targets = bank.episodes()
    pick = rng.integers(0, len(scenes), t.train_crops)
    crops = render_crops(jax.random.PRNGKey(t.seed), bank.tasks(scenes[pick], targets[pick]),
                         cfg, augment=True, progress=progress)
    if not banks:
        return crops
    tasks = _target_tasks(banks)
    pick = rng.integers(0, int(tasks.tag.shape[0]), t.target_crops)
    more = render_crops(jax.random.PRNGKey(t.seed + 3), jax.tree.map(lambda x: x[pick], tasks),
                        cfg, augment=True, progress=progress)
    return concat_crops(crops, more)


def validation_banks(cfg: Config) -> list:
    """The held-out banks `grasp_train.val_banks`, sorted by path (the order of
    `validation_crops`)."""
    return _banks("grasp_train.val_banks", cfg.grasp_train.val_banks)


def validation_crops(cfg: Config, progress=None) -> CropSet:
    """The grasping view above every designated target of the validation banks, bank after
    bank (`validation_banks`)."""
    tasks = _target_tasks(validation_banks(cfg))
    return render_crops(jax.random.PRNGKey(cfg.grasp_train.seed + 2), tasks, cfg,
                        augment=False, progress=progress)


def ggcnn_loss(params, network: GGCNN, depth: jax.Array, maps: dict) -> jax.Array:
    """GG-CNN's loss: Σ over the four maps of the mean squared error (angle maps weighted)."""
    out = network.apply(params, depth[..., None])
    weight = {"quality": 1.0, "cos": maps["angle_weight"], "sin": maps["angle_weight"],
              "width": 1.0}
    return sum(jnp.mean(weight[k] * (out[k] - maps[k]) ** 2) for k in MAPS)


def make_step(network: GGCNN, optimizer: optax.GradientTransformation, batch_size: int,
              patch: int):
    """One Adam step on a batch drawn (with fold_in(key, step)) from the training arrays: a
    random `patch` x `patch` cut of each drawn crop (the whole crop when `patch` is its size;
    the network is fully convolutional, so smaller patches buy more steps per second)."""
    def cut(x, corner):
        return jax.lax.dynamic_slice(x, (corner[0], corner[1]), (patch, patch))

    def step(params, opt_state, i, key, depth, maps):
        k_idx, k_cut = jax.random.split(jax.random.fold_in(key, i))
        idx = jax.random.randint(k_idx, (batch_size,), 0, depth.shape[0])
        corner = jax.random.randint(k_cut, (batch_size, 2), 0, depth.shape[1] - patch + 1)
        d = jax.vmap(cut)(depth[idx], corner)
        m = jax.tree.map(lambda x: jax.vmap(cut)(x[idx], corner), maps)
        loss, grads = jax.value_and_grad(ggcnn_loss)(params, network, d, m)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss
    return jax.jit(step)


@functools.lru_cache(maxsize=4)
def _predictor(network: GGCNN, cfg: Config):
    """Jitted, vmapped over crops: the loss and the best grasp (u, v, angle, opening px, found)
    of the whole crop and inside the RF attention mask (post-processed maps, `select_peak`)."""
    intr = grasp_intrinsics(cfg)
    g = cfg.grasp

    def one(params, depth, maps, estimate, cam_pos, cam_rot):
        loss = ggcnn_loss(params, network, depth[None], jax.tree.map(lambda m: m[None], maps))
        out = network.apply(params, depth[None, :, :, None])
        pp = post_process({k: v[0] for k, v in out.items()}, g.sigma)
        mask = attention_mask(intr, cam_pos, cam_rot, depth, estimate, g.attention_radius,
                              g.min_surface_height)
        rows = []
        for m in (jnp.ones_like(mask), mask):
            index, found = select_peak(pp["quality"], m)
            v, u = jnp.divmod(index, intr.width)
            rows.append(jnp.stack([u, v, pp["angle"].reshape(-1)[index],
                                   pp["width"].reshape(-1)[index] * g.max_width_px,
                                   found.astype(jnp.float32)]))
        return loss, rows[0], rows[1]

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0)))


def predict(network: GGCNN, params, cfg: Config, crops: CropSet, chunk: int = 64) -> dict:
    """`_predictor` over all crops in chunks: {"loss", "best", "in_mask"} (numpy).

    Args:
      network: the GG-CNN module (`init_ggcnn`).
      params: its parameters.
      cfg: the whole config (grasp crop, smoothing, attention mask).
      crops: the N crops to predict on (`render_crops`).
      chunk: crops per jitted call.

    Returns:
      {"loss": (N,) GG-CNN loss per crop, "best": (N, 5) and "in_mask": (N, 5) rows of
      (u px, v px, angle rad, opening px, found) for the peak of the whole crop and the peak
      inside the RF attention mask}.
    """
    run = _predictor(network, cfg)
    parts = []
    for s in range(0, len(crops), chunk):
        sl = slice(s, s + chunk)
        parts.append(jax.device_get(run(params, crops.depth[sl], jax.tree.map(
            lambda m: m[sl], crops.maps), crops.estimate[sl], crops.cam_pos[sl],
            crops.cam_rot[sl])))
    loss, best, in_mask = (np.concatenate(x) for x in zip(*parts))
    return {"loss": loss, "best": best, "in_mask": in_mask}


def score(pred: dict, crops: CropSet) -> dict:
    """The rectangle criterion over crops that hold a ground-truth grasp."""
    truth = [jax.tree.map(lambda x: x[i], crops.truth) for i in range(len(crops))]
    has = np.array([t["present"].any() for t in truth])
    out = {"val_loss": float(pred["loss"].mean()), "val_crops": int(has.sum())}
    for name in ("best", "in_mask"):
        ok = [bool(p[4]) and grasp_correct(*p[:4], t) for p, t, h in
              zip(pred[name], truth, has) if h]
        out[f"val_{name}_correct"] = float(np.mean(ok)) if ok else float("nan")
    return out


def validate(network: GGCNN, params, cfg: Config, crops: CropSet) -> dict:
    return score(predict(network, params, cfg, crops), crops)


def run_grasp_training(cfg: Config, out_dir: Path, resume: bool = False,
                       on_progress: Callable[[dict], None] | None = None,
                       on_status: Callable[[str], None] | None = None) -> dict:
    """Trains (or resumes) GG-CNN into `out_dir`; returns the last validation record.

    Args:
      cfg: the whole config (grasp_train, grasp; its hash goes in the checkpoint header).
      out_dir: run directory: config.json, metrics.jsonl, checkpoint.msgpack, ggcnn.msgpack.
      resume: continue the checkpoint in `out_dir`; without it an existing run is refused.
      on_progress: called with every log and validation record (dict), or None.
      on_status: called with one-line status messages (rendering, training), or None.

    Returns:
      The last record: step, loss, steps_per_second and the validation numbers (val_loss,
      val_crops, val_best_correct, val_in_mask_correct), wall_s (s).
    """
    t = cfg.grasp_train
    out_dir = Path(out_dir)
    ckpt = out_dir / CHECKPOINT
    if t.patch_size > cfg.grasp.crop_size:
        raise ConfigError("grasp_train.patch_size", t.patch_size,
                          f"must not exceed grasp.crop_size {cfg.grasp.crop_size}")
    if not resume and ckpt.exists():
        raise FileExistsError(f"{out_dir} already holds a run; pass --resume to continue it or "
                              f"choose another --out")
    network, params = init_ggcnn(jax.random.PRNGKey(t.seed), cfg.grasp.crop_size)
    schedule = optax.cosine_decay_schedule(t.learning_rate, t.steps, alpha=0.1)
    optimizer = optax.adam(schedule)
    carry = {"params": params, "opt_state": optimizer.init(params), "step": jnp.int32(0)}
    header = {"kind": "ggcnn-train-state", "config_hash": config_hash(cfg)}
    if resume:
        carry, _ = load(ckpt, carry, expect=header)
        if int(carry["step"]) > t.steps:
            raise CheckpointError(f"{ckpt}: at step {int(carry['step'])}, beyond "
                                  f"grasp_train.steps={t.steps}")
    status = on_status or (lambda msg: None)
    status("rendering training crops")  # after the checks: a refused resume renders nothing
    train = training_crops(cfg, lambda i, n: status(f"rendering training crops {i}/{n}"))
    status("rendering validation crops")
    val = validation_crops(cfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2) + "\n")
    step = make_step(network, optimizer, t.batch_size, t.patch_size)
    key = jax.random.PRNGKey(t.seed + 1)
    depth, maps = jnp.asarray(train.depth), jax.tree.map(jnp.asarray, train.maps)
    params, opt_state, done = carry["params"], carry["opt_state"], int(carry["step"])
    record, losses, t0, start = {}, [], time.perf_counter(), done
    status("training")
    while done < t.steps:
        params, opt_state, loss = step(params, opt_state, done, key, depth, maps)
        done += 1
        losses.append(loss)
        if done % t.log_interval == 0 or done == t.steps:
            rate = (done - start) / max(time.perf_counter() - t0, 1e-9)
            record = {"step": done, "loss": float(np.mean(jax.device_get(losses))),
                      "steps_per_second": rate}
            losses = []
            if on_progress is not None:
                on_progress(record)
        if done % t.checkpoint_interval == 0 or done == t.steps:
            record = {**record, **validate(network, params, cfg, val),
                      "wall_s": time.perf_counter() - t0}
            with open(out_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            # the weights first, then the checkpoint that marks the step done (as rfusion train)
            save_ggcnn(out_dir / WEIGHTS, params, cfg,
                       {"step": done, "validation": {k: v for k, v in record.items()
                                                     if k.startswith("val_")}})
            save(ckpt, {"params": params, "opt_state": opt_state, "step": jnp.int32(done)},
                 {**header, "step": done})
            if on_progress is not None:
                on_progress(record)
    if not record:  # resumed a finished run: its last validation
        record = json.loads((out_dir / "metrics.jsonl").read_text().splitlines()[-1])
    return record
