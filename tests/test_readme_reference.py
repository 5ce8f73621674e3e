"""The README's reference sections say what the code declares. *Parameters*: every parameter of
the plant and of the PD controller is named there, every default the README gives in its `name`
(unit, value) form is the node's default, the rig table is the shipped rig.yaml. *Topics and
messages*: every field of the project's messages, with its type. The nodes' parameters are read
from nodes created here, the messages from their .msg files; the README is read as text."""
import ast
import math
import re
from pathlib import Path

import pytest
import rclpy
from rclpy.parameter import Parameter

from flexcart_controller.pd_node import PDControllerNode
from flexcart_plant.plant_node import PlantNode

README = Path(__file__).resolve().parents[1] / 'README.md'
RCLPY_OWN = {'use_sim_time', 'start_type_description_service'}


def _section(title: str) -> str:
    return README.read_text().split(f'\n### {title}', 1)[1].split('\n##', 1)[0]


@pytest.fixture(scope='module')
def declared():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        nodes = {'plant': PlantNode(context=context),
                 'controller': PDControllerNode(context=context, parameter_overrides=[
                     Parameter('kp', value=20.0), Parameter('kd', value=1.0)])}
        out = {k: {name: p.value for name, p in n._parameters.items() if name not in RCLPY_OWN}
               for k, n in nodes.items()}
        for node in nodes.values():
            node.destroy_node()
        return out
    finally:
        rclpy.shutdown(context=context)


SECTIONS = {'plant': ('The rig:', 'Plant node (`plant_node`)'), 'controller': ('Controller node (`pd_controller`)',)}


@pytest.mark.parametrize('node', ['plant', 'controller'])
def test_every_parameter_of_the_node_is_named_in_its_readme_section(declared, node):
    text = ''.join(_section(t) for t in SECTIONS[node])
    named = set(re.findall(r'`([a-z_]+)`', text))
    missing = sorted(set(declared[node]) - named)
    assert not missing, f'README, {node} parameters: not named {missing}'


@pytest.mark.parametrize('node', ['plant', 'controller'])
def test_every_default_the_readme_gives_is_the_nodes(declared, node):
    text = ' '.join(''.join(_section(t) for t in SECTIONS[node]).split())
    given = re.findall(r'`([a-z_]+)` \((?:[^,()]+), (-?[0-9][0-9.e-]*)\b', text)
    given = [(name, value) for name, value in given if name in declared[node]]
    assert len(given) >= 3, given        # the README's form, still found
    for name, value in given:
        default = declared[node][name]
        assert isinstance(default, (int, float)) and math.isclose(float(value), default), \
            f'README says {name} defaults to {value}, the {node} node to {default!r}'


def test_the_rig_table_gives_the_shipped_rig_yaml(declared):
    """`| key / key | value unit / value unit | meaning |`: each value (a number or a list; a µ
    prefix on its unit scales it by 1e-6; a part with a unit alone shares the number before it,
    as in `0.00767 N·m/A / V·s/rad`) is the shipped rig.yaml's, as the plant declares it."""
    rows = [line.split(' | ') for line in _section('The rig:').splitlines() if line.startswith('| `')]
    checked = set()
    for row in rows:
        keys = re.findall(r'`([a-z_0-9]+)`', row[0])
        values = row[1].split(' / ')
        assert len(values) == len(keys), row
        shown = None
        for key, value in zip(keys, values):
            number = re.match(r'\s*(\[[^\]]*\]|-?[0-9][0-9.e-]*)\s*(\S*)', value)
            if number is not None:
                shown = ast.literal_eval(number.group(1))
                if number.group(2).startswith('µ'):
                    shown = shown * 1e-6
            assert shown is not None, row
            actual = declared['plant'][key]
            assert shown == pytest.approx(actual, rel=1e-12), f'README: {key} = {value}, rig.yaml: {actual!r}'
            checked.add(key)
    assert len(checked) >= 20, sorted(checked)


MSG_DIR = Path(__file__).resolve().parents[1] / 'ros2_ws' / 'src' / 'flexcart_msgs' / 'msg'


@pytest.mark.parametrize('message', ['EncoderCounts', 'MotorCommand', 'PlantState'])
def test_the_readme_names_every_field_of_the_message_with_its_type(message):
    """*Topics and messages*: the message's bullet names each field of its .msg file, and a type
    written beside a name (`int32[] counts`) is the field's type."""
    text = README.read_text().split('\n## Topics and messages', 1)[1].split('\n## ', 1)[0]
    bullet = ' '.join(text.split(f'- **{message}**:', 1)[1].split('\n- **', 1)[0].split())
    fields = [line.split('#', 1)[0].split() for line in (MSG_DIR / f'{message}.msg').read_text().splitlines()]
    fields = [f for f in fields if len(f) == 2]
    assert fields
    typed = dict((name, t) for t, name in re.findall(r'`([a-z0-9_/]+(?:\[\])?) ([a-z_]+)`', bullet))
    for field_type, name in fields:
        assert f'`{name}`' in bullet or name in typed, f'README, {message}: field {name} not named'
        if name in typed:
            assert typed[name] == field_type, f'README, {message}.{name}: {typed[name]}, the .msg: {field_type}'
