"""Scenes: the object library, piles settled by physics, categories and banks.

`scene_from_mujoco` turns any MuJoCo model made of primitives into fixed `Scene` slots. On top of
it:

* `LIBRARY`: 15 everyday items, each ONE MuJoCo geom (sphere, capsule or box), so that slot j of
  a scene is body j of its model and physics and the depth camera see the same shape. MJX 3.17
  has no cylinder-box or ellipsoid-box collision, so round items are capsules (bottles, cans,
  tape rolls, tools) or spheres (balls, a plush toy); there are no cylinders or ellipsoids.
* `sample_drop`: the initial conditions of one scene, deterministic from (category, seed, scene
  index, attempt): objects at random poses around 0-3 pile centres (§6.2), stacked from the table
  up by bounding spheres so that nothing starts interpenetrating.
* `settle`: one function, two backends on the same MJCF models: MuJoCo's C `mujoco.rollout`
  (default on CPU) and MJX (`mjx.step` under `lax.scan`, `vmap` over scenes; default
  on an accelerator).
* `check_settled`: settling is checked, not assumed (speeds and penetration, in MuJoCo's C engine
  for both backends); a failed scene is re-dropped with the next attempt number.
* Categories: `train` (§6.2: 0-3 piles of 35 objects, any object may be the target) and the five
  of Fig. 7 (§7: 5-15 distractors; in NLOS the target is hidden from every camera pose above,
  checked by ray casting with `rfusion_jax.camera.ray_scene`), whose NLOS targets lie under two
  flat covers; `BURIED_CATEGORIES` (`nlos_one_pile_buried`, ...; generator version 3) bury them
  by the drop itself: the target lies at a random drop point of either pile, two covers fall
  onto it, the rest of its pile onto both.
* Banks: `generate_bank`, `save_bank`, `load_bank` (versioned `.npz`, JSON header, no pickle),
  and `Bank.task` / `Bank.tasks` give `envs.search.Task`s.

Fixed slot layout. Every scene of a bank has the same number of slots with the same geom type in
each slot (`slot_layout`: the library's type mix, interleaved); a scene chooses which item of that
type fills a slot, and which slots are used. Unused slots are parked at rest on the table far
outside the workspace and are inactive in the Scene. So all models of a bank share one structure:
`mujoco.rollout` takes them as a list, and MJX stacks their (numeric) model arrays and vmaps over
models and states alike, which is what lets the two backends run the very same scenes.
"""

from envs.scenes.banks import (
    BANK_ARRAYS,
    Bank,
    BankError,
    generate_bank,
    generator_version,
    load_bank,
    save_bank,
)
from envs.scenes.convert import scene_from_mujoco
from envs.scenes.drops import (
    BURIED_CATEGORIES,
    CATEGORIES,
    EVAL_CATEGORIES,
    TRAIN,
    sample_drop,
    scenario,
    top_height,
)
from envs.scenes.library import LIBRARY, slot_layout
from envs.scenes.physics import build_model, check_settled, in_workspace, scene_model, settle
from envs.scenes.visibility import target_visibility

__all__ = [
    "BANK_ARRAYS", "BURIED_CATEGORIES", "Bank", "BankError", "CATEGORIES", "EVAL_CATEGORIES",
    "LIBRARY", "TRAIN", "build_model", "check_settled", "generate_bank", "generator_version",
    "in_workspace", "load_bank", "sample_drop", "save_bank", "scenario", "scene_from_mujoco",
    "scene_model", "settle", "slot_layout", "target_visibility", "top_height",
]
