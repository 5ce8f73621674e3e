"""The rig's two quantizers: the D/A converter (volts -> code -> volts) and the cart encoders
(position -> counts -> position). One definition each, used by the rig (also on its per-step fast
path), the offline simulation and the nodes.

A command is the voltage asked for at the motor (Va, the input of G1): the D/A is written
v / amplifier_gain and the amplifier multiplies it back, as a QUARC model's amplifier-gain
compensation block does before its HIL write. With the gain-1 cable nothing changes.

D/A rounding: LSB = 2*dac_range / 2^dac_bits (20 V / 4096 = 4.8828125 mV on the Q4);
code = round(v / LSB) (ties to even, numpy's rint), clipped to [-2^(bits-1), 2^(bits-1) - 1];
the D/A outputs code * LSB. +-5 V is exactly code +-1024, so the saturated motor voltage is
exact.

Encoder: the Q4 counter is zeroed at start-up, so counts measure the displacement d from the
start position. We take the counter to be zeroed with the encoder in the middle of a count cell
(edges at +-(k + 1/2) counts from the start), so the count is the signed number of edges
crossed, floor(d / res + 1/2): nearest-count rounding with a symmetric +-res/2 error (a floor at
the start would bias every reading by -res/2). Optional Gaussian noise (std in counts) jitters
the edge positions. The counter is `encoder_bits` wide and signed: counts wrap modulo 2^bits into
[-2^(bits-1), 2^(bits-1)).
"""
from __future__ import annotations

import math

from .params import RigParams


# -- D/A ---------------------------------------------------------------------------------------

def dac_lsb(params: RigParams) -> float:
    """The D/A step (V): 2*dac_range / 2^dac_bits."""
    return 2.0 * params.dac_range / (1 << params.dac_bits)


def dac_unclipped_code(commanded_voltage: float, lsb: float) -> int:
    """round(v / LSB), ties to even (Python's round() on a float, like numpy's rint)."""
    return round(commanded_voltage / lsb)


def clip_code(code: int, half_code: int) -> int:
    """A code clipped to the converter's range [-half_code, half_code - 1] (half_code = 2^(bits-1))."""
    return min(max(code, -half_code), half_code - 1)


def dac_code(commanded_voltage: float, params: RigParams) -> int:
    """The D/A code for a commanded motor voltage: round(v / gain / LSB) (ties to even), clipped
    to the code range."""
    v = float(commanded_voltage)
    if not math.isfinite(v):
        raise ValueError(f'commanded voltage must be finite, got {v!r}')
    return clip_code(dac_unclipped_code(v / params.amplifier_gain, dac_lsb(params)), 1 << (params.dac_bits - 1))


def volts_from_code(code: int, lsb: float) -> float:
    """The D/A output for a code (V): code * LSB."""
    return code * lsb


def dac_output(commanded_voltage: float, params: RigParams) -> float:
    """Voltage at the motor terminals (V): the D/A's code of v / gain, times the gain, then
    +-voltage_limit."""
    out = volts_from_code(dac_code(commanded_voltage, params), dac_lsb(params)) * params.amplifier_gain
    return float(min(max(out, -params.voltage_limit), params.voltage_limit))


# -- encoders ----------------------------------------------------------------------------------

def encoder_count(displacement: float, resolution: float, bits: int, noise: float = 0.0) -> int:
    """Counts for one displacement from the start-up position (m): floor(d/res + 1/2 + noise), wrapped."""
    half = 1 << (bits - 1)
    return (math.floor(displacement / resolution + 0.5 + noise) + half) % (1 << bits) - half


def wrap_counts(counts, bits: int):
    """Signed wrap of a counter of `bits` bits: into [-2^(bits-1), 2^(bits-1))."""
    import numpy as np
    half = 1 << (bits - 1)
    return (np.asarray(counts, dtype=np.int64) + half) % (1 << bits) - half


def position_to_counts(displacement, params: RigParams, noise=0.0):
    """encoder_count of every displacement (m) of an array (noise broadcast against it), int64."""
    import numpy as np
    d, jitter = np.broadcast_arrays(np.asarray(displacement, dtype=float), np.asarray(noise, dtype=float))
    res, bits = params.encoder_resolution, params.encoder_bits
    counts = [encoder_count(float(a), res, bits, float(b)) for a, b in zip(d.ravel(), jitter.ravel())]
    return np.array(counts, dtype=np.int64).reshape(d.shape)


def position_from_counts(counts, resolution: float, origin=0.0):
    """Displacement in metres for encoder counts: counts * resolution (plus `origin`, the start-up
    position, if known). A float for a scalar count, an ndarray for an array of counts."""
    if isinstance(counts, int):      # the nodes' per-sample path: no array
        return float(counts * resolution + origin)
    import numpy as np
    pos = np.asarray(counts) * resolution + origin
    return float(pos) if pos.ndim == 0 else pos


def counts_to_position(counts, params: RigParams, origin=0.0):
    """position_from_counts with the rig's encoder resolution."""
    return position_from_counts(counts, params.encoder_resolution, origin)
