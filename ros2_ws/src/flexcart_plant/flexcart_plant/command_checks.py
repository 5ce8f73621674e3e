"""What makes a MotorCommand implausible, before it may reach the D/A (the plant is a motor
driver: every message is untrusted). Ownership of the motor is the node's (PlantNode._check_command)."""
from __future__ import annotations

import math
import time


def implausible_command(msg, command_range: float, realtime_window=None):
    # msg: a flexcart_runtime.wire.CommandSample (voltage, sample, stamp_ns)
    """(kind, detail) when the MotorCommand cannot be a plausible one, else None.

    Refused: a non-finite voltage, one beyond the D/A range (+-command_range V at the motor:
    RigParams.command_range, dac_range times the amplifier gain; not clipped), a
    negative stamp; in realtime (realtime_window = (plant start, system ns; command_timeout, s))
    also a stamp from before the plant started or from the future, by more than command_timeout."""
    v = msg.voltage
    stamp_ns = msg.stamp_ns
    if not math.isfinite(v):
        return 'MotorCommand with a non-finite voltage', f'voltage {v!r} (sample {msg.sample})'
    if abs(v) > command_range:
        return ('MotorCommand beyond the D/A range',
                f'{v:g} V is beyond the D/A range +-{command_range:g} V (sample {msg.sample})')
    if stamp_ns < 0:
        return 'MotorCommand stamped before the run', f'stamp {stamp_ns * 1e-9:.9g} s is negative'
    if realtime_window is not None:
        start_ns, command_timeout = realtime_window
        slack = int(command_timeout * 1e9)
        if stamp_ns < start_ns - slack:
            return ('MotorCommand stamped before the run',
                    f'stamp {(stamp_ns - start_ns) * 1e-9:.6g} s before the plant started')
        now_ns = time.time_ns()
        if stamp_ns > now_ns + slack:
            return ('MotorCommand stamped in the future',
                    f'stamp {(stamp_ns - now_ns) * 1e-9:.6g} s ahead of the plant clock')
    return None


def answers_no_published_sample(msg, latest_sample: int):
    """(kind, detail) when the command answers a sample beyond `latest_sample`, else None: no
    controller can answer a sample the plant has not published (MotorCommand.sample is a uint64,
    PlantState.command_sample an int64: 2^63 once ended the plant). Judged for the motor's owner
    only: another source's commands are refused as foreign whatever they answer."""
    if msg.sample > latest_sample:
        return ('MotorCommand answering a sample never published',
                f'sample {msg.sample} is beyond the latest sample {latest_sample}')
    return None
