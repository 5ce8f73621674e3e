"""After a node died mid-run: the safe stop (the plant and the recorder run on until the carts
are at rest at 0 V) and the fault record beside the bag.

The plant and the recorder run on for the plant's command_timeout (its amplifier goes to 0 V)
plus REST_TIME for the carts to come to rest (from 0.6 m/s, the fastest at 5 V, they are below
1 mm/s 0.62 s after 0 V: the Rig at 0 V, back-EMF braking), before the rest is stopped. In
lockstep the plant first waits its lockstep_timeout (wall) for the lost controller; sim time
stands still meanwhile.
"""
from __future__ import annotations

import time
from pathlib import Path

from .processes import describe_exit

REST_TIME = 1.0                # s
FAULT_FILE = 'flexcart_fault.yaml'   # written into the bag directory after a node died


def _param_float(items, name: str, default: float) -> float:
    """The float value of `name` among 'name:=value' strings, else default."""
    for item in items:
        key, _, value = item.partition(':=')
        if key == name:
            try:
                return float(value)
            except ValueError:
                return default
    return default


def safe_stop_window(mode: str, plant_items) -> float:
    """s wall the plant and the recorder run on after a node died (see REST_TIME)."""
    window = _param_float(plant_items, 'command_timeout', 0.05) + REST_TIME
    if mode == 'lockstep':
        window += _param_float(plant_items, 'lockstep_timeout', 5.0)
    return window


def write_fault(bag_path, fault: dict) -> None:
    """The fault record beside the bag's metadata (read by `flexcart analyze`)."""
    import yaml
    try:
        (Path(bag_path) / FAULT_FILE).write_text(yaml.safe_dump(fault, sort_keys=False))
    except OSError:
        pass   # no bag directory (the recorder never started): the error message says it all


def safe_stop(procs: dict, started: bool, name: str, mode: str, plant_items, fault: dict) -> str:
    """`name` died mid-run: keep the plant and the recorder running through the safe-stop window
    (the plant's command_timeout drives its amplifier to 0 V, the carts come to rest, the recorder
    records it), fill `fault`, and return the message naming the node and how it ended.
    started: the plant's first sample is out (before it nothing moved: no safe stop to wait for)."""
    detected_ns = time.time_ns()
    how = procs[name].how_it_ended()
    fault.update(node=name, how=describe_exit(procs[name].poll()), detected_unix_ns=detected_ns)
    plant, recorder = procs.get('plant'), procs.get('recorder')
    if name == 'recorder' or plant is None or plant.poll() is not None:
        return how
    if not started:
        return how + ' (before the run started)'
    window = safe_stop_window(mode, plant_items)
    t_end = time.monotonic() + window
    while time.monotonic() < t_end and plant.poll() is None and (recorder is None or recorder.poll() is None):
        for proc in procs.values():
            proc.sample_cpu()
        time.sleep(0.02)
    fault['safe_stop_window_s'] = window
    return f'{how}; plant and recorder kept running {window:g} s (safe stop) before the rest was stopped'
