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


def test_eval_refuses_comparing_a_model_with_itself_in_one_line(tmp_path):
    for extra, said in ((["--compare-model", "gaussian"], "already has rf.model = gaussian"),
                        (["--compare-policy", str(ROOT / "checkpoints/policy.msgpack")],
                         "needs --compare-model")):
        out = subprocess.run([sys.executable, str(ROOT / "rfusion_cli.py"), "eval", *extra,
                              "--out", str(tmp_path / "o")], capture_output=True, text=True,
                             cwd=ROOT, timeout=600)
        assert out.returncode == 2 and said in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


PACKAGES = ("rfusion_jax", "envs", "agents", "hardware")


def _module_imports(path: Path) -> set[str]:
    """Every module `path` imports, at its top or inside a function: `a.b` for `import a.b`,
    `a.b.c` for `from a.b import c` (a submodule or a name), `a.b` as well."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_each_layer_imports_only_the_layers_below():
    banned = {"rfusion_jax": {"envs", "agents", "hardware", "rfusion_cli", "mujoco", "flax",
                              "optax", "matplotlib"},
              "envs": {"agents", "hardware", "rfusion_cli", "flax", "optax"},
              "agents": {"hardware", "rfusion_cli"},
              "hardware": {"rfusion_cli"}}
    for package, forbidden in banned.items():
        for path in (ROOT / package).rglob("*.py"):
            bad = {m.split(".")[0] for m in _module_imports(path)} & forbidden
            assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_no_import_cycle_between_the_project_modules():
    modules = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {m: {i for i in _module_imports(p) if i in modules and i != m}
             for m, p in modules.items()}
    # a package's __init__ gathers its own submodules: that edge is not a cycle by itself
    graph = {m: {i for i in deps if not (i.startswith(m + ".") and
                                         modules[m].name == "__init__.py")}
             for m, deps in graph.items()}
    state: dict[str, int] = {}  # 1 on the current path, 2 done

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            assert state.get(d) != 1, "import cycle: " + " -> ".join(path + [m, d])
            if d not in state:
                visit(d, path + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    assert len(modules) > 40  # the walk saw the subpackages


def test_no_project_module_is_longer_than_600_lines():
    long = {str(p.relative_to(ROOT)): n for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 600}
    assert not long, f"split these modules: {long}"
