"""The parameters file: the shipped values load, bad values are refused with one line naming the
key, and chains are extended the documented way."""
import math
import os

import pytest
import yaml

from flexcart_core.params import ParamsError, default_params_path, load_params, params_from_dict, with_n_carts

ROOT_RIG = default_params_path()


@pytest.fixture(scope='module')
def shipped():
    return load_params()


def test_shipped_file_holds_appendix_a_values(shipped):
    assert shipped.n_carts == 2
    assert shipped.masses == (0.96, 0.47)
    assert shipped.cart_friction == (0.002, 0.002)
    assert shipped.spring_stiffness == (142.0,) and shipped.spring_damping == (2.2,)
    assert (shipped.pinion_radius, shipped.gear_ratio) == (0.00635, 3.71)
    assert (shipped.torque_constant, shipped.backemf_constant) == (0.00767, 0.00767)
    assert (shipped.armature_resistance, shipped.armature_inductance) == (2.6, 180e-6)
    assert (shipped.motor_friction, shipped.motor_inertia) == (0.000018, 3.9e-7)
    assert shipped.travel == 0.814 and shipped.encoder_resolution == 2.275e-5
    assert shipped.voltage_limit == 5.0 and shipped.encoder_bits == 24 and shipped.dac_bits == 12


def write(tmp_path, data, name='p.yaml'):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def expect_one_line_error(tmp_path, data, *words):
    with pytest.raises(ParamsError) as info:
        load_params(write(tmp_path, data))
    message = str(info.value)
    assert '\n' not in message
    for w in words:
        assert w in message, message
    return message


def test_missing_key_is_named(tmp_path, shipped):
    data = shipped.as_dict()
    del data['spring_damping']
    expect_one_line_error(tmp_path, data, 'missing', 'spring_damping')


def test_unknown_key_is_named(tmp_path, shipped):
    data = shipped.as_dict()
    data['spring_stifness'] = [1.0]
    expect_one_line_error(tmp_path, data, 'unknown', 'spring_stifness')


@pytest.mark.parametrize('value', [0.0, -0.47])
def test_non_positive_mass_is_refused(tmp_path, shipped, value):
    data = shipped.as_dict()
    data['masses'] = [0.96, value]
    expect_one_line_error(tmp_path, data, 'masses[1]', '> 0')


def test_negative_friction_is_refused_but_zero_allowed(tmp_path, shipped):
    data = shipped.as_dict()
    data['cart_friction'] = [0.002, 0.0]
    assert load_params(write(tmp_path, data)).cart_friction == (0.002, 0.0)
    data['motor_friction'] = -1e-6
    expect_one_line_error(tmp_path, data, 'motor_friction', '>= 0')


@pytest.mark.parametrize('key,value,words', [
    ('armature_resistance', float('nan'), ('armature_resistance', 'finite')),
    ('pinion_radius', float('inf'), ('pinion_radius', 'finite')),
    ('spring_stiffness', [float('-inf')], ('spring_stiffness[0]', 'finite')),
    ('travel', '0.814', ('travel', 'number', 'str')),
    ('gear_ratio', True, ('gear_ratio', 'number', 'bool')),
    ('masses', [0.96, 'heavy'], ('masses[1]', 'number')),
    ('masses', 0.96, ('masses', 'list')),
    ('encoder_bits', 24.5, ('encoder_bits', 'integer')),
    ('torque_constant', None, ('torque_constant', 'number')),
])
def test_bad_values_are_refused_naming_the_key(tmp_path, shipped, key, value, words):
    data = shipped.as_dict()
    data[key] = value
    expect_one_line_error(tmp_path, data, *words)


@pytest.mark.parametrize('key,value,words', [
    ('cart_friction', [0.002], ('cart_friction', 'needs 2')),
    ('spring_stiffness', [142.0, 142.0], ('spring_stiffness', 'needs 1')),
    ('spring_damping', [], ('spring_damping', 'needs 1')),
    ('masses', [], ('masses', 'non-empty')),
])
def test_wrong_list_lengths_are_refused(tmp_path, shipped, key, value, words):
    data = shipped.as_dict()
    data[key] = value
    expect_one_line_error(tmp_path, data, *words)


def test_a_parameters_file_cannot_run_code(tmp_path):
    """The file is untrusted input: a YAML tag that would build a Python object (and call
    os.system on load with an unsafe loader) is refused with the one-line error, never run."""
    marker = tmp_path / 'ran'
    bad = tmp_path / 'tagged.yaml'
    bad.write_text(f"masses: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ParamsError, match='not valid YAML'):
        load_params(bad)
    assert not marker.exists()


def test_file_problems_are_one_line(tmp_path):
    with pytest.raises(ParamsError, match='does not exist'):
        load_params(tmp_path / 'absent.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('masses: [0.96, 0.47\n')
    with pytest.raises(ParamsError, match='not valid YAML'):
        load_params(bad)
    empty = tmp_path / 'empty.yaml'
    empty.write_text('')
    with pytest.raises(ParamsError, match='empty'):
        load_params(empty)
    listy = tmp_path / 'list.yaml'
    listy.write_text('- 1\n- 2\n')
    with pytest.raises(ParamsError, match='mapping'):
        load_params(listy)


def test_voltage_limit_beyond_dac_and_amplifier_is_refused(shipped):
    with pytest.raises(ParamsError, match='voltage_limit'):
        shipped.replace(voltage_limit=12.0)


def test_with_n_carts_extends_by_repeating_last_cart_and_coupling(shipped):
    four = with_n_carts(shipped, 4)
    assert four.masses == (0.96, 0.47, 0.47, 0.47)
    assert four.cart_friction == (0.002,) * 4
    assert four.spring_stiffness == (142.0,) * 3 and four.spring_damping == (2.2,) * 3
    one = with_n_carts(shipped, 1)
    assert one.masses == (0.96,) and one.spring_stiffness == () and one.spring_damping == ()
    assert with_n_carts(shipped, 2) is shipped
    assert load_params(n_carts=3).n_carts == 3


@pytest.mark.parametrize('bad', [0, -1, 2.0, True, '3'])
def test_with_n_carts_refuses_non_positive_or_non_integer(shipped, bad):
    with pytest.raises(ParamsError, match='carts'):
        with_n_carts(shipped, bad)


def test_one_cart_file_cannot_be_extended(shipped):
    with pytest.raises(ParamsError, match='1-cart'):
        with_n_carts(with_n_carts(shipped, 1), 3)


def test_params_from_dict_round_trips_as_dict(shipped):
    again = params_from_dict(shipped.as_dict())
    assert again == shipped
    assert all(math.isfinite(v) for v in again.masses)


def test_a_file_that_is_not_text_or_has_no_end_is_refused_in_one_line(tmp_path):
    """Untrusted input: bytes that are no UTF-8 text once gave UnicodeDecodeError (a traceback in
    the plant, 'internal error' in the CLI); /dev/zero was read until memory ran out."""
    binary = tmp_path / 'binary.yaml'
    binary.write_bytes(b'\x7fELF\x02\x01\x01\x00' + bytes(range(128, 256)))
    with pytest.raises(ParamsError, match='not UTF-8 text') as info:
        load_params(binary)
    assert '\n' not in str(info.value)
    with pytest.raises(ParamsError, match='not a regular file'):
        load_params('/dev/zero')
    big = tmp_path / 'big.yaml'
    big.write_text('# ' + 'x' * (1 << 20) + '\n')
    with pytest.raises(ParamsError, match='larger than 1 MiB'):
        load_params(big)


@pytest.mark.parametrize('key,value,words', [
    ('encoder_bits', 33, ('encoder_bits', '<= 32', 'int32')),
    ('encoder_bits', 2000, ('encoder_bits', '<= 32')),
    ('dac_bits', 33, ('dac_bits', '<= 32')),
    ('dac_bits', 2000, ('dac_bits', '<= 32')),
    ('dac_range', 1e9, ('dac_range', '<= 100')),
])
def test_counter_and_dac_sizes_no_rig_has_are_refused(tmp_path, shipped, key, value, words):
    """An encoder counter wider than EncoderCounts' int32 ended the plant mid-run (struct.error);
    dac_bits 2000 ended simulate in OverflowError; a 1e9 V D/A range (a step of ~0.5 MV: 5 V
    rounds to 0) gave a plant that never moved, silently."""
    data = shipped.as_dict()
    data[key] = value
    expect_one_line_error(tmp_path, data, *words)


def test_the_widest_counters_and_dac_range_allowed_load(tmp_path, shipped):
    data = shipped.as_dict()
    data.update(encoder_bits=32, dac_bits=32, dac_range=100.0)
    p = load_params(write(tmp_path, data))
    assert (p.encoder_bits, p.dac_bits, p.dac_range) == (32, 32, 100.0)


def test_numbers_in_exponent_notation_are_numbers(tmp_path, shipped):
    """YAML 1.1 (PyYAML) reads 1e-4 and 1.0e300 as text, YAML 1.2 and rcl's parser as numbers: a
    user who writes armature_inductance: 1.8e-4 means the number."""
    text = (ROOT_RIG.read_text()
            .replace('armature_inductance: 0.00018', 'armature_inductance: 1.8e-4')
            .replace('armature_resistance: 2.6', 'armature_resistance: 26e-1')
            .replace('motor_inertia: 3.9e-07', 'motor_inertia: 39E-8'))
    assert '1.8e-4' in text and '26e-1' in text
    path = tmp_path / 'exp.yaml'
    path.write_text(text)
    p = load_params(path)
    assert (p.armature_inductance, p.armature_resistance, p.motor_inertia) == (1.8e-4, 2.6, 3.9e-7)
    path.write_text(text.replace('travel: 0.814', "travel: '8.14e-1'"))
    with pytest.raises(ParamsError, match='travel: expected a number, got str'):
        load_params(path)                      # a quoted string is still text


def test_hostile_yaml_is_refused_in_one_line_without_hanging(tmp_path):
    """A 2 KB file of nested aliases (9^9 list elements) hung every command: the error message
    printed the whole value. A FIFO without a writer hung at open; mixed key types and a
    400-digit integer were 'internal errors'; a key given twice silently took the last value."""
    rig = ROOT_RIG.read_text()
    value = '&a0 [' + ', '.join(['1.0'] * 9) + ']'
    for i in range(1, 9):
        value = f'&a{i} [{value}, ' + ', '.join([f'*a{i - 1}'] * 8) + ']'
    path = tmp_path / 'bomb.yaml'
    path.write_text(rig.replace('masses: [0.96, 0.47]', f'masses: [{value}, 0.47]'))
    assert len(path.read_text()) < 4000
    with pytest.raises(ParamsError) as info:
        load_params(path)
    assert len(str(info.value)) - len(str(path)) < 200 and '\n' not in str(info.value)
    fifo = tmp_path / 'fifo'
    os.mkfifo(fifo)
    with pytest.raises(ParamsError, match='not a regular file'):
        load_params(fifo)
    for extra, words in (('1: 2\nzzz: 3\n', 'unknown parameter'), ('~: 1\n', 'unknown parameter'),
                         ('masses: [9.0, 0.47]\n', 'masses: given twice')):
        path.write_text(rig + extra)
        with pytest.raises(ParamsError, match=words):
            load_params(path)
    path.write_text(rig.replace('masses: [0.96, 0.47]', 'masses: [' + '9' * 400 + ', 0.47]'))
    with pytest.raises(ParamsError, match=r'masses\[0\]: must be finite'):
        load_params(path)
