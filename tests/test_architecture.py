"""The shape of the code (issue 16): which package may import which, and how big a module may grow.

Layers, lowest first (README "Architecture"):
  flexcart_core       pure Python/numpy: no ROS, nothing of ours above it
  flexcart_runtime    the nodes' shared runtime: rclpy, nothing of ours
  flexcart_plant, flexcart_controller, flexcart_recorder: ROS nodes on core (+ runtime, msgs);
                      not on each other
  flexcart_tools      library modules, and commands (flexcart_tools.commands) that only the CLI
                      imports
Checked by reading the sources (ast), not by trusting a list kept by hand.
"""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros2_ws' / 'src'
TOOLS = ROOT / 'tools' / 'flexcart_tools'
OURS = ('flexcart_core', 'flexcart_runtime', 'flexcart_plant', 'flexcart_controller', 'flexcart_recorder',
        'flexcart_tools', 'flexcart_msgs')
ROS_PYTHON = ('rclpy', 'rcl_interfaces', 'rosgraph_msgs', 'std_msgs', 'builtin_interfaces', 'flexcart_msgs',
              'ament_index_python', 'rosidl_runtime_py', 'rpyutils')

MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80


def package_dir(name: str) -> Path:
    return TOOLS if name == 'flexcart_tools' else SRC / name / name


def modules(name: str) -> dict[str, Path]:
    """dotted module name -> file, for every module of one of our Python packages."""
    top = package_dir(name)
    out = {}
    for path in sorted(top.rglob('*.py')):
        rel = path.relative_to(top.parent).with_suffix('')
        parts = list(rel.parts)
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join(parts)] = path
    return out


def imports_of(module: str, path: Path) -> set[str]:
    """Absolute dotted names this module imports (relative imports resolved; names of a
    from-import included, so `from pkg import mod` counts as importing pkg.mod)."""
    package = module if path.name == '__init__.py' else module.rsplit('.', 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split('.')
                base = base[:len(base) - (node.level - 1)]
                target = '.'.join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found.add(target)
            found.update(f'{target}.{a.name}' for a in node.names)
    return found


def top_levels(names) -> set[str]:
    return {n.split('.')[0] for n in names}


# ------------------------------------------------------------------------------ the core is pure

def test_every_core_module_imports_with_ros_made_unimportable():
    names = sorted(modules('flexcart_core'))
    assert len(names) > 15
    script = textwrap.dedent(f'''
        import importlib, importlib.abc, sys
        BLOCKED = {ROS_PYTHON!r} + ('flexcart_plant', 'flexcart_controller', 'flexcart_runtime',
                                    'flexcart_recorder', 'flexcart_tools')
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in BLOCKED:
                    raise ImportError(f'{{name}} is blocked: the core must not need it')
        sys.meta_path.insert(0, Block())
        for name in {names!r}:
            importlib.import_module(name)
        assert not any(m.split('.')[0] in BLOCKED for m in sys.modules), sorted(sys.modules)
        print('imported', len({names!r}))
    ''')
    env = dict(os.environ)
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert f'imported {len(names)}' in out.stdout


def test_the_core_imports_nothing_of_ours_but_itself():
    for module, path in modules('flexcart_core').items():
        ours = top_levels(imports_of(module, path)) & set(OURS)
        assert ours <= {'flexcart_core'}, (module, ours)


def test_the_runtime_imports_nothing_of_ours_but_itself():
    for module, path in modules('flexcart_runtime').items():
        ours = top_levels(imports_of(module, path)) & set(OURS)
        assert ours <= {'flexcart_runtime'}, (module, ours)


# ------------------------------------------------------------------------------ the ROS packages

@pytest.mark.parametrize('node_package, others', [
    ('flexcart_controller', {'flexcart_plant', 'flexcart_recorder', 'flexcart_tools'}),
    ('flexcart_plant', {'flexcart_controller', 'flexcart_recorder', 'flexcart_tools'}),
    ('flexcart_recorder', {'flexcart_plant', 'flexcart_controller', 'flexcart_tools'}),
])
def test_node_packages_do_not_import_or_depend_on_each_other(node_package, others):
    for module, path in modules(node_package).items():
        assert not top_levels(imports_of(module, path)) & others, module
    for exe in (SRC / node_package / 'bin').glob('*'):     # the executables, docstrings included
        assert not any(re.search(rf'\b{o}\b', exe.read_text()) for o in others), exe
    assert not depends(node_package) & others


def depends(package: str) -> set[str]:
    root = ET.parse(SRC / package / 'package.xml').getroot()
    return {e.text.strip() for e in root if e.tag in ('depend', 'exec_depend', 'build_depend')}


PYTHON_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
               'sympy': 'python3-sympy', 'distributed': 'python3-dask-distributed',
               'dask': 'python3-dask-distributed', 'mcap': 'python3-mcap', 'rosbags': 'python3-rosbags',
               'matplotlib': 'python3-matplotlib'}


@pytest.mark.parametrize('package', ['flexcart_core', 'flexcart_runtime', 'flexcart_plant',
                                     'flexcart_controller', 'flexcart_recorder'])
def test_every_package_xml_lists_what_its_code_imports(package):
    imported = set()
    for module, path in modules(package).items():
        imported |= top_levels(imports_of(module, path))
    for exe in (SRC / package / 'bin').glob('*') if (SRC / package / 'bin').is_dir() else []:
        imported |= top_levels(imports_of(f'{package}.bin', exe))
    needed = {n for n in imported if n in OURS or n in ROS_PYTHON} - {package, 'rpyutils', 'rosidl_runtime_py'}
    needed |= {PYTHON_KEYS[n] for n in imported if n in PYTHON_KEYS}
    missing = needed - depends(package)
    assert not missing, f'{package}/package.xml lacks {sorted(missing)}'
    declared_ours = {d for d in depends(package) if d.startswith('flexcart_')}
    assert declared_ours <= needed, f'{package}/package.xml declares unused {sorted(declared_ours - needed)}'


# ------------------------------------------------------------------------------ library vs commands

def test_no_library_module_imports_a_command_module():
    for module, path in modules('flexcart_tools').items():
        if module.startswith('flexcart_tools.commands') or module == 'flexcart_tools.cli':
            continue
        bad = {n for n in imports_of(module, path) if n.startswith('flexcart_tools.commands')}
        assert not bad, (module, bad)


def test_commands_do_not_import_each_other_except_their_shared_arguments():
    for module, path in modules('flexcart_tools').items():
        if not module.startswith('flexcart_tools.commands.'):
            continue
        other = {n for n in imports_of(module, path)
                 if n.startswith('flexcart_tools.commands.') and n.split('.')[2] != 'common'
                 and n.split('.')[2] != module.split('.')[2]}
        assert not other, (module, other)


# ------------------------------------------------------------------------------ sizes

def product_files():
    for name in OURS[:-1]:
        yield from modules(name).values()


def test_no_product_file_is_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in product_files()
            if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES}
    assert not long, long


def test_no_function_is_over_80_lines():
    long = {}
    for path in product_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long[f'{path.relative_to(ROOT)}:{node.name}'] = n
    assert not long, long


def test_the_controller_node_imports_neither_numpy_nor_scipy():
    """A controller meant for a real rig starts fast: its module needs rclpy, the messages and the
    core's PD law, not the numerics stack (issue 17: the nodes import only what they use)."""
    script = ('import sys, flexcart_controller.pd_node\n'
              'print(sorted(m for m in sys.modules if m.split(".")[0] in ("numpy", "scipy", "flexcart_plant")))')
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == '[]'
