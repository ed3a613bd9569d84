"""The layout's rules, read from the source (AST only; nothing is imported).

Every module of the two packages (tests, helpers and benchmarks are out of scope) must keep to:

- no import cycle (lazy imports inside functions count: a cycle is a design fault either way);
- no private ``_name`` taken from another module (``from m import _x`` or ``m._x``);
- rclpy only in the node modules and in replay (everything else runs without ROS);
- torch not imported at module level outside the modules that are torch by nature (the rest
  must import, and their tests run, without it; lazy imports inside functions are fine);
- a module imports only its own layer or lower ones (``LAYERS``, the data flow of the offline
  package, with the onboard package below all of it: it never imports the offline tools).

The last test shows the checker can fail: a copy of the packages with forbidden imports added.
"""
from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple

# Package (or subpackage) -> layer; a module may import its own layer and lower ones. The
# longest matching prefix decides, so the thin commands at the top of offroad_vla_training are
# the highest layer.
LAYERS: Dict[str, int] = {
    'offroad_vla_planner': 0,
    'offroad_vla_training.common': 1,
    'offroad_vla_training.data': 2,
    'offroad_vla_training.language': 3,
    'offroad_vla_training.records': 4,
    'offroad_vla_training.training': 5,
    'offroad_vla_training.evaluation': 6,
    'offroad_vla_training.demo': 7,
    'offroad_vla_training': 8,
}
PACKAGES = ('offroad_vla_planner', 'offroad_vla_training')
# The only modules that may import rclpy (at any depth).
ROS_MODULES = frozenset({
    'offroad_vla_planner.planner_node',
    'offroad_vla_planner.node_diagnostics',
    'offroad_vla_planner.node_output',
    'offroad_vla_planner.node_odometry',
    'offroad_vla_planner.node_lifecycle',
    'offroad_vla_planner.node_run',
    'offroad_vla_planner.node_parameters',
    'offroad_vla_planner.node_entry',
    'offroad_vla_training.evaluation.replay',
})
# The only modules that may import torch at module level: they subclass or wrap torch/
# transformers objects. Every other module (trajectory, prompting, plan, answer_format, pixels,
# poses, messages, metrics, occupancy, the records and data modules, ...) is pure at import.
TORCH_MODULES = frozenset({
    'offroad_vla_planner.decoding',
    'offroad_vla_planner.constraint',
    'offroad_vla_planner.generation',
})


@dataclass(frozen=True)
class Import:
    importer: str
    target: str             # the imported module (resolved to a package module when it is one)
    names: Tuple[str, ...]  # names taken with ``from target import ...``; () for ``import``
    line: int
    top_level: bool


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def read_modules(root: Path) -> Dict[str, ast.Module]:
    modules = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob('*.py')):
            modules[module_name(root, path)] = ast.parse(path.read_text(), str(path))
    return modules


def _absolute(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ''
    base = importer.split('.')
    base = base if is_package else base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return '.'.join(base + ([node.module] if node.module else []))


def imports_of(name: str, tree: ast.Module, modules: Dict[str, ast.Module],
               is_package: bool = False) -> Iterator[Import]:
    top = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(name, alias.name, (), node.lineno, id(node) in top)
        elif isinstance(node, ast.ImportFrom):
            target = _absolute(name, is_package, node)
            plain = []
            for alias in node.names:
                sub = f'{target}.{alias.name}'
                if sub in modules:  # ``from package import module``: an edge to the module
                    yield Import(name, sub, (), node.lineno, id(node) in top)
                else:
                    plain.append(alias.name)
            if plain or not node.names:
                yield Import(name, target, tuple(plain), node.lineno, id(node) in top)


def _module_aliases(tree: ast.Module, imports: List[Import], modules) -> Dict[str, str]:
    """Local names bound to package modules (``import a.b as m``, ``from a import b``)."""
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in modules and alias.asname:
                    aliases[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            for alias in node.names:
                for imp in imports:
                    if imp.line == node.lineno and imp.target.endswith('.' + alias.name):
                        aliases[alias.asname or alias.name] = imp.target
    return aliases


def layer_of(module: str) -> Optional[int]:
    best = None
    for prefix, layer in LAYERS.items():
        if module == prefix or module.startswith(prefix + '.'):
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, layer)
    return None if best is None else best[1]


def _private(name: str) -> bool:
    return name.startswith('_') and not (name.startswith('__') and name.endswith('__'))


def _cycles(graph: Dict[str, set]) -> List[List[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def problems(root: Path) -> List[str]:
    """Every rule broken in the packages under ``root``, one line each."""
    modules = read_modules(root)
    packages = {module_name(root, path) for package in PACKAGES
                for path in (root / package).rglob('__init__.py')}
    found = []
    graph: Dict[str, set] = {}
    for name, tree in modules.items():
        imports = list(imports_of(name, tree, modules, name in packages))
        layer = layer_of(name)
        if layer is None:
            found.append(f'layer: {name} is in no package of LAYERS')
        for imp in imports:
            head = imp.target.split('.')[0]
            where = f'{name}:{imp.line}'
            if head == 'rclpy' and name not in ROS_MODULES:
                found.append(f'rclpy: {where} imports {imp.target} (not a node module)')
            if head == 'torch' and imp.top_level and name not in TORCH_MODULES:
                found.append(f'torch: {where} imports {imp.target} at module level')
            if head not in PACKAGES:
                continue
            if imp.target != name and imp.target not in packages:
                graph.setdefault(name, set()).add(imp.target)
            for private in filter(_private, imp.names):
                found.append(f'private: {where} imports {private} from {imp.target}')
            target_layer = layer_of(imp.target)
            if layer is not None and target_layer is not None and target_layer > layer:
                found.append(f'layer: {where} ({layer}) imports {imp.target} ({target_layer})')
        aliases = _module_aliases(tree, imports, modules)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in aliases and _private(node.attr) \
                    and aliases[node.value.id] != name:
                found.append(f'private: {name}:{node.lineno} uses '
                             f'{aliases[node.value.id]}.{node.attr}')
    for cycle in _cycles(graph):
        found.append('cycle: ' + ' <-> '.join(cycle))
    return found


REPO_ROOT = Path(__file__).resolve().parents[1]
# The commands users run (``python -m``, console scripts): thin modules at the top.
COMMANDS = tuple(f'offroad_vla_training.{name}' for name in (
    'build_sft', 'build_orpo', 'sft', 'orpo', 'evaluate', 'replay', 'synthetic', 'metrics_cli',
    'tiny_model'))


def test_the_packages_keep_the_import_rules():
    assert problems(REPO_ROOT) == []


def test_every_module_has_a_layer_and_the_commands_are_thin():
    modules = read_modules(REPO_ROOT)
    assert all(layer_of(name) is not None for name in modules)
    for command in COMMANDS:
        assert command in modules, command
    assert 'offroad_vla_training.demo.__main__' in modules
    for name in COMMANDS + ('offroad_vla_training.demo.__main__',):
        for node in modules[name].body:  # a docstring, the import of main, __all__, __main__
            assert isinstance(node, (ast.Expr, ast.ImportFrom, ast.Assign, ast.If)), name
            assert not isinstance(node, ast.ImportFrom) or [a.name for a in node.names] == [
                'main'], name


def test_the_checker_reports_forbidden_imports(tmp_path):
    """A copy of the packages plus modules that break each rule: each is reported."""
    for package in PACKAGES:
        shutil.copytree(REPO_ROOT / package, tmp_path / package,
                        ignore=shutil.ignore_patterns('__pycache__'))
    assert problems(tmp_path) == []
    data = tmp_path / 'offroad_vla_training' / 'data'
    (data / 'bad_up.py').write_text(
        'from offroad_vla_training.evaluation.metrics import MetricsAccumulator\n')
    (data / 'bad_private.py').write_text(
        'from offroad_vla_training.data import frames\n'
        'from offroad_vla_training.data.orad3d import _hidden\n\n\n'
        'def f():\n    return frames._secret\n')
    (data / 'bad_ros.py').write_text('import torch\n\n\ndef f():\n    import rclpy\n')
    (data / 'cycle_a.py').write_text('from offroad_vla_training.data import cycle_b\n')
    (data / 'cycle_b.py').write_text('def f():\n    from . import cycle_a\n')
    (tmp_path / 'offroad_vla_planner' / 'bad_onboard.py').write_text(
        'from offroad_vla_training.data.frames import Frame\n')
    found = problems(tmp_path)
    expected = [
        'layer: offroad_vla_training.data.bad_up:1 (2) imports '
        'offroad_vla_training.evaluation.metrics (6)',
        'private: offroad_vla_training.data.bad_private:2 imports _hidden from '
        'offroad_vla_training.data.orad3d',
        'private: offroad_vla_training.data.bad_private:6 uses '
        'offroad_vla_training.data.frames._secret',
        'torch: offroad_vla_training.data.bad_ros:1 imports torch at module level',
        'rclpy: offroad_vla_training.data.bad_ros:5 imports rclpy (not a node module)',
        'cycle: offroad_vla_training.data.cycle_a <-> offroad_vla_training.data.cycle_b',
        'layer: offroad_vla_planner.bad_onboard:1 (0) imports '
        'offroad_vla_training.data.frames (2)',
    ]
    assert sorted(found) == sorted(expected)
