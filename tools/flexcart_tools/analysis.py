"""What a recorded run (bags.RunData) shows: the passive cart's stepinfo and SSE from the
encoder and from ground truth, the spec, peaks, whether the bag can be a record of the rig at
all, what the safety counters and a recorded fault say, and the linear prediction for its gains.
Times in s, positions in m, SI throughout."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from flexcart_core.spec import spec_checks, steady_state_error
from flexcart_core.errors import FlexcartError
from flexcart_core.stepinfo import sampled_stepinfo


def analyze_run(data, setpoint: float, params=None) -> dict:
    """Figures of a RunData (bags.load_run). Times in s, positions in m, SI throughout."""
    res = data.meta_float('encoder_resolution', params.encoder_resolution if params else 2.275e-5)
    enc, st = data.encoder, data.state
    y_enc = enc['counts'][:, -1] * res
    x_true = st['position'][:, -1]
    y_true = x_true - x_true[0] if st['sample'][0] == 0 else x_true - x_true[0]
    out = {'setpoint': setpoint, 'samples': dict(data.samples), 'complete': data.complete,
           'problems': list(data.problems), 'duration': float(st['t'][-1])}
    for name, t, y in (('encoder', enc['t'], y_enc), ('ground_truth', st['t'], y_true)):
        if t.size < 2:
            raise FlexcartError(f'bag {data.path}: fewer than 2 {name} samples')
        info = sampled_stepinfo(t, y, y_initial=0.0)
        tail = max(1, int(round(0.01 * y.size)))
        y_final = float(np.mean(y[-tail:]))
        sse = steady_state_error(setpoint, y_final)
        out[name] = {'stepinfo': info, 'sse': sse, 'final_value': y_final,
                     'meets_spec': spec_checks(True, info, sse)}
    # The keys of `closed-loop`: the measured (encoder) view is the one the spec is judged on.
    out['stepinfo'] = out['encoder']['stepinfo']
    out['sse'] = out['encoder']['sse']
    out['meets_spec'] = out['encoder']['meets_spec']
    out['peaks'] = {'voltage': float(np.max(np.abs(st['voltage']))),
                    'current': float(np.max(np.abs(st['current']))),
                    'power': float(np.max(np.abs(st['power'])))}
    if data.command is not None and data.command['applied'].any():
        out['peaks']['command'] = float(np.max(np.abs(data.command['voltage'][data.command['applied']])))
    out['end_stop_samples'] = int(np.count_nonzero(st['at_end_stop'].any(axis=1)))
    out['timed_out_samples'] = int(np.count_nonzero(st['timed_out'][1:]))
    out['rejected_commands'] = int(st['rejected'][-1])
    return out


# ------------------------------------------------------------------------------ safety (issue 13)
# Self-contained: reads only RunData fields (encoder/state/command arrays, meta, path).
MAX_SPEED = 10.0          # m/s: faster than any cart of the rig can move (0.6 m/s at 5 V)
JUMP_MARGIN = 50          # counts beyond MAX_SPEED between two samples (noise, quantization)
REST_SPEED = 1e-3         # m/s: below this on every cart the carts are "at rest"


def implausible_reasons(data, travel: float = 0.814) -> list[str]:
    """Why the bag cannot be a record of the rig ([] when it can): figures from it would be
    nonsense. Encoder counts beyond the travel or jumping faster than a cart can move, encoder
    sample numbers beyond the plant's, plant_state stamps out of order."""
    reasons = []
    res = data.meta_float('encoder_resolution', 2.275e-5)
    rate = data.meta_float('plant_rate', 1000.0)
    enc, st = data.encoder, data.state
    if enc is not None and enc['sample'].size:
        counts = enc['counts']
        far = np.abs(counts).max() * res
        if far > travel:
            reasons.append(f'encoder counts up to {int(np.abs(counts).max())} ({far:.3g} m from the start; '
                           f'the travel is {travel:g} m)')
        if counts.shape[0] > 1:
            dk = np.diff(enc['sample']).astype(float)
            jump = np.abs(np.diff(counts, axis=0)).max(axis=1)
            limit = MAX_SPEED * dk / rate / res + JUMP_MARGIN
            bad = np.nonzero(jump > limit)[0]
            if bad.size:
                i = int(bad[0])
                reasons.append(f'encoder jumps {int(jump[i])} counts in {int(dk[i])} sample(s) at sample '
                               f'{int(enc["sample"][i + 1])} ({bad.size} such jumps; a cart moves at most '
                               f'{limit[i]:.0f} counts at {MAX_SPEED:g} m/s)')
        # A controller tick's encoder messages go out before their PlantStates: a plant killed
        # between the two leaves the encoder up to one tick (D samples) ahead.
        tick = max(1, int(round(rate / data.meta_float('controller_rate', 500.0))))
        if st is not None and st['sample'].size and enc['sample'][-1] > st['sample'][-1] + tick:
            reasons.append(f'encoder sample numbers up to {int(enc["sample"][-1])}, the plant reached '
                           f'{int(st["sample"][-1])}')
    if st is not None and st['sample'].size > 1 and np.any(np.diff(st['stamp']) < 0):
        reasons.append('plant_state stamps go backwards')
    return reasons


def safety_report(data) -> dict:
    """Refused commands (PlantState counters), the applied command's age, commands stamped outside
    the run, and the fault the launcher recorded (flexcart_fault.yaml beside the metadata): which
    node, how it ended, when, and when the plant reached 0 V and the carts came to rest."""
    import yaml
    st, cmd = data.state, data.command
    out = {'foreign_commands': int(st['foreign'][-1]) if 'foreign' in st else 0,
           'implausible_commands': int(st['implausible'][-1]) if 'implausible' in st else 0}
    age = st.get('command_age')
    if age is not None and np.isfinite(age).any():
        a = age[np.isfinite(age)]
        out['command_age'] = {'p50': float(np.percentile(a, 50)), 'p99': float(np.percentile(a, 99)),
                              'max': float(a.max())}
    if cmd is not None and cmd['t'].size and st['t'].size:
        # A minute off the run: no clock of this host (the recorder writes such messages at the
        # last sane bag time, the plant refuses them).
        outside = (cmd['t'] < -60.0) | (cmd['t'] > st['t'][-1] + 60.0)
        out['commands_stamped_outside_run'] = int(np.count_nonzero(outside))
    try:
        fault = yaml.safe_load((Path(data.path) / 'flexcart_fault.yaml').read_text())
    except (OSError, yaml.YAMLError):
        fault = None
    if not isinstance(fault, dict):
        out['fault'] = None
        return out
    t0_ns = int(st['stamp'][0]) - int(round(st['t'][0] * 1e9))
    f = {'node': fault.get('node'), 'how': fault.get('how'), 'detected_at': None, 'last_command_at': None,
         'zero_volts_at': None, 'time_to_zero_volts': None, 'at_rest_at': None}
    if fault.get('mode') == 'realtime' and fault.get('detected_unix_ns'):
        f['detected_at'] = (int(fault['detected_unix_ns']) - t0_ns) * 1e-9   # bag time (system clock)
    before = cmd['t'][cmd['applied']] if cmd is not None else np.array([])
    if f['detected_at'] is not None:
        before = before[before <= f['detected_at'] + 0.05]
    if before.size:
        f['last_command_at'] = float(before.max())
        after = (st['t'] > f['last_command_at']) & st['timed_out'] & (st['voltage'] == 0.0)
        if after.any():
            i = int(np.argmax(after))
            f['zero_volts_at'] = float(st['t'][i])
            f['time_to_zero_volts'] = f['zero_volts_at'] - f['last_command_at']
            still = np.abs(st['velocity'][i:]).max(axis=1) < REST_SPEED
            # at rest from the first sample after which every sample is below REST_SPEED
            moving = np.nonzero(~still)[0]
            j = 0 if moving.size == 0 else int(moving[-1]) + 1
            if j < still.size:
                f['at_rest_at'] = float(st['t'][i + j])
    out['fault'] = f
    return out


def deadline_report(data, until: float | None = None) -> dict:
    """The nodes' deadline misses from the bag's diagnostics (their last report: the run's
    totals, the counters being cumulative), per node: {counter: count}, the scheduling its process
    got ('scheduling', realtime only), how many reports warned and the time of the last ('t').
    until (s, bag time): only the reports stamped up to then. Empty for a bag without them."""
    out = {}
    for status in data.diagnostics:
        if until is not None and status['t'] > until:
            continue
        node = status['name'].split(':')[0]
        entry = out.setdefault(node, {'reports': 0, 'warnings': 0})
        entry['reports'] += 1
        entry['warnings'] += int(status['level'] > 0)
        entry['t'] = status['t']
        for key, value in status['values'].items():
            try:
                entry[key] = int(value)
            except ValueError:
                entry[key] = value
    return out


def linear_prediction(data, setpoint: float, params):
    """The continuous linear loop for the bag's gains (flexcart_core.simulate), or None."""
    from flexcart_core.simulate import simulate
    m = data.meta
    try:
        kp, kd = float(m['kp']), float(m['kd'])
    except (KeyError, ValueError):
        return None
    duration = float(data.state['t'][-1])
    if not duration > 0:
        return None
    try:
        return simulate(params, kp, kd, setpoint=setpoint, duration=duration, fidelity='linear',
                        tau=data.meta_float('tau', 0.005), pd_form=m.get('pd_form', 'filtered-derivative'),
                        plant_rate=data.meta_float('plant_rate', 1000.0),
                        derivative_on=m.get('derivative_on', 'error'),
                        initial_position=data.state['position'][0])
    except (ValueError, TypeError):
        return None
