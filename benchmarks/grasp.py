"""GG-CNN by the rectangle criterion on the held-out banks, per category, for several weights.

    python benchmarks/grasp.py [--ggcnn W.msgpack ...] [--set KEY=VALUE ...] [--out FILE]

The validation crops of `rfusion train-grasp` (`agents/grasping/train.py: validation_crops`:
the grasping view `grasp.view_height` above every designated target of `grasp_train.val_banks`,
the same depth noise), scored by `score` bank by bank and over all: the best grasp of the crop
and the best grasp inside the RF attention mask (IoU > 0.25 with a ground-truth grasp, angle
within 30°). Prints one JSON object; paths in it are relative to the repository.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from agents.grasping.ggcnn import SHIPPED, load_ggcnn
from agents.grasping.labels import CropSet
from agents.grasping.train import predict, score, validation_banks, validation_crops
from rfusion_jax.config import config_from_dict
from rfusion_jax.files import repo_relative, write_atomic


def _part(crops: CropSet, sl: slice) -> CropSet:
    return CropSet(crops.depth[sl], {k: v[sl] for k, v in crops.maps.items()},
                   {k: v[sl] for k, v in crops.truth.items()}, crops.estimate[sl],
                   crops.cam_pos[sl], crops.cam_rot[sl])


def _slice(pred: dict, sl: slice) -> dict:
    return {k: v[sl] for k, v in pred.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ggcnn", type=Path, nargs="+", default=[SHIPPED],
                    help="GG-CNN weights to score (default: the shipped ones)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args(argv)
    cfg = config_from_dict({}, args.overrides)
    t0 = time.perf_counter()
    banks = validation_banks(cfg)
    crops = validation_crops(cfg)
    ends = np.cumsum([0] + [b.num_scenes for b in banks])
    parts = {b.category: slice(int(lo), int(hi)) for b, lo, hi in zip(banks, ends, ends[1:])}
    result = {"view_height_m": cfg.grasp.view_height, "val_banks": cfg.grasp_train.val_banks,
              "overrides": args.overrides, "weights": {}}
    for path in args.ggcnn:
        network, params, _ = load_ggcnn(path, cfg)
        pred = predict(network, params, cfg, crops)
        rows = {c: score(_slice(pred, sl), _part(crops, sl)) for c, sl in parts.items()}
        rows["all"] = score(pred, crops)
        result["weights"][repo_relative(path)] = rows
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(result, indent=2) + "\n"
    if args.out is not None:
        write_atomic(args.out, text.encode())
    print(text, end="")
    return result


if __name__ == "__main__":
    main()
