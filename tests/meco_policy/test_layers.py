"""meco_policy's layers import only downwards, no command imports another, and project imports sit at module top."""
import ast
from functools import lru_cache
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[2] / "meco_policy"
COMMANDS = ("train", "evaluate", "ablate", "report", "depth_probe", "demo", "mask")
PROJECT = ("meco_policy", "meco_envs", "robot_loop", "drivers", "robots")


def _layer(module: str) -> int:
    """0 errors, 1 model, 2 pipeline, 3 the commands, cli.py and the package's lazy API."""
    parts = module.split(".")
    if parts[:2] == ["meco_policy", "errors"]:
        return 0
    return {"model": 1, "pipeline": 2}.get(parts[1] if len(parts) > 1 else "", 3)


@lru_cache(maxsize=1)
def _modules() -> dict[str, ast.Module]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(p for p in parts if p != "__init__")] = ast.parse(path.read_text())
    return out


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, imported module) of every import statement under `tree`."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return found


@pytest.mark.parametrize("module", sorted(_modules()))
def test_a_module_imports_only_from_its_layer_or_below(module):
    tree = _modules()[module]
    for line, name in _imports(tree):
        if not name.startswith("meco_policy."):
            continue
        target = name if name.split(".")[1] in ("model", "pipeline") else ".".join(name.split(".")[:2])
        assert _layer(target) <= _layer(module), f"{module}:{line} imports {name} from a layer above"
        if module.split(".")[-1] in COMMANDS:
            assert target.split(".")[1] not in COMMANDS, f"{module}:{line}: a command imports command {name}"


def test_project_imports_are_made_at_module_level_unless_a_comment_says_why():
    inside = []
    for module, tree in _modules().items():
        source = (PACKAGE.parent / (module.replace(".", "/") + ".py"))
        if not source.is_file():
            source = PACKAGE.parent / module.replace(".", "/") / "__init__.py"
        lines = source.read_text().splitlines()
        for fn in (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))):
            for line, name in _imports(fn):
                if name.split(".")[0] in PROJECT and "# here:" not in lines[line - 1]:
                    inside.append(f"{module}:{line} {name}")
    assert inside == []
