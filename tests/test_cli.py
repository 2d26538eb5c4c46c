"""The command line end to end, and the package layering."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_demo_command_runs_end_to_end(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "rfusion_cli.py"), "demo", "--episodes",
                          "1", "--out", str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "fusion.png").stat().st_size > 10_000
    assert "array scan" in out.stdout and "localized after" in out.stdout
    assert (tmp_path / "retrieval.gif").stat().st_size > 10_000


def test_eval_refuses_an_unknown_method(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "rfusion_cli.py"), "eval", "--methods",
                          "rfusion,teleport", "--bank", str(ROOT / "data/eval_los_scattered.npz"),
                          "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT,
                         timeout=600)
    assert out.returncode == 2 and "teleport" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_each_layer_imports_only_the_layers_below():
    banned = {"rfusion_jax": {"envs", "agents", "hardware", "rfusion_cli", "mujoco", "flax",
                              "optax"},
              "envs": {"agents", "hardware", "rfusion_cli", "flax", "optax"},
              "agents": {"hardware", "rfusion_cli"},
              "hardware": {"rfusion_cli"}}
    for package, forbidden in banned.items():
        for path in (ROOT / package).rglob("*.py"):
            bad = _imports(path) & forbidden
            assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"
