"""The layout's rules, checked on the source: no import circles, the stages do not import each other
(coarse/ and refine/ meet only in stages.py, config.py, selection.py and the shared layers), and
the CLI's defaults are the configuration's."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest
import typer

import genflow_cli
from genflow_cli.cli import app
from genflow_cli.config import PipelineConfig

PACKAGE = Path(genflow_cli.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that `name` imports anywhere in its file (inside functions too)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
            submodules = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
            found |= set(submodules) if submodules else {target} & modules.keys()
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("genflow_cli"):
            found |= {node.module} & modules.keys()
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names} & modules.keys()
    return found - {name}


GRAPH = {name: _imports(name, path, _modules()) for name, path in _modules().items()}


def test_there_are_no_import_circles():
    done, on_path = set(), []

    def visit(name):
        if name in on_path:
            pytest.fail("import circle: " + " -> ".join(on_path[on_path.index(name):] + [name]))
        if name in done:
            return
        on_path.append(name)
        for other in sorted(GRAPH[name]):
            visit(other)
        on_path.pop()
        done.add(name)

    for name in sorted(GRAPH):
        visit(name)


@pytest.mark.parametrize("stage, others", [
    ("coarse", ("refine", "eval", "train", "synth")),
    ("refine", ("coarse", "eval", "train", "synth")),
    ("features", ("coarse", "refine", "eval", "train", "synth")),
    ("geometry", ("coarse", "refine", "eval", "train", "synth", "features")),
    ("stages", ("coarse", "refine", "eval", "train", "synth")),  # where the two stages meet
    ("config", ("coarse", "refine", "eval", "train", "synth")),
    ("selection", ("coarse", "refine", "eval", "train", "synth")),
])
def test_a_stage_imports_the_shared_layers_not_the_other_stages(stage, others):
    above = {"pipeline", "cli", "api", "build", "estimate", "cluster", "workers", "track", "viz"}
    for name, imported in GRAPH.items():
        if name.startswith(f"genflow_cli.{stage}"):
            wrong = {m for m in imported if m.split(".")[1] in others or m.split(".")[1] in above}
            assert not wrong, f"{name} imports {sorted(wrong)}"


def _option_defaults(command: str) -> dict[str, object]:
    group = typer.main.get_command(app)
    return {p.name: p.default for p in group.commands[command].params}


@pytest.mark.parametrize("command", ["estimate", "refine", "bop-csv"])
def test_the_cli_defaults_are_the_configurations(command):
    options = _option_defaults(command)
    config = inspect.signature(PipelineConfig.from_options).parameters
    shared = [name for name in config if name in options]
    assert len(shared) >= 5, shared
    for name in shared:
        assert options[name] == config[name].default, name
    built = PipelineConfig.from_options(**{name: options[name] for name in shared})
    assert built == PipelineConfig()  # the CLI's defaults make the default configuration
