"""The ROS part of `flexcart scope`: a node of its own that watches the rig and retunes the PD.

`ScopeNode` (node `flexcart_scope`, in the rig's namespace):
    takes   `encoder` (EncoderCounts) and `plant_state` (PlantState), best effort, every
            sample, into `scope_data.ScopeData` (which decimates what goes to the page);
    listens `/parameter_events` for the controller's changes (whoever makes them);
    calls   the controller's (`flexcart_pd_controller`) real parameter services:
            GetParameters to read its parameters back, SetParameters to change kp / kd /
            setpoint; the plant's (`flexcart_plant`) GetParameters once for its rate and limits.

Cost to the graph: the two 1 kHz subscriptions live on a second node that no executor serves
(as the recorder's), and a 10 ms timer takes what the middleware queued in one batch, so the
scope wakes 100 times a second, not 2,000. Best effort: the plant's reliable writers keep no
history for the scope and never wait for it.
"""
from __future__ import annotations

import math
import threading
import time

import rclpy
from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, PlantState

from ..bags import decode_encoder, decode_state
from .data import Limits, ScopeData

CONTROLLER_NODE = 'flexcart_pd_controller'
PLANT_NODE = 'flexcart_plant'
# What the page shows of the controller (read back), and what it may change at run time.
CONTROLLER_PARAMETERS = ('kp', 'kd', 'setpoint', 'tau', 'pd_form', 'derivative_on', 'prefilter_tau',
                         'rate_limit', 'rate', 'voltage_limit', 'mode')
SETTABLE = ('kp', 'kd', 'setpoint')
PLANT_PARAMETERS = ('rate', 'mode', 'voltage_limit', 'max_current', 'encoder_resolution', 'n_carts')
SAMPLE_QOS = QoSProfile(depth=500, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
TAKE_PERIOD = 0.02      # s between batch takes of the samples (the caller's loop)
READBACK_PERIOD = 1.0   # s between read-backs of the controller's parameters (events make most)


class ScopeNode(Node):
    """The scope's ROS side. `data` receives the samples; `controller` holds the read-back."""

    def __init__(self, data: ScopeData, *, namespace: str = '', context=None):
        super().__init__('flexcart_scope', namespace=namespace or None, context=context,
                         start_parameter_services=False)
        self.data = data
        self._lock = threading.Lock()
        self.controller: dict = {}          # name -> value, as read back from the controller
        self.controller_seen = None         # time.monotonic() of the last successful read-back
        self.plant: dict = {}
        self.events_seen = 0
        self.taken = {'encoder': 0, 'plant_state': 0}
        # Messages of a batch whose layout differs from its first message's (a plant restarted
        # with another number of carts or frame_id within one batch): not shown.
        self.dropped = {'encoder': 0, 'plant_state': 0}
        # The 1 kHz subscriptions: on a node no executor serves; _take polls them.
        self.sample_node = Node('flexcart_scope_samples', namespace=namespace or None, context=context,
                                start_parameter_services=False)
        self.sub_encoder = self.sample_node.create_subscription(EncoderCounts, 'encoder', _never, SAMPLE_QOS,
                                                                raw=True)
        self.sub_state = self.sample_node.create_subscription(PlantState, 'plant_state', _never, SAMPLE_QOS,
                                                              raw=True)
        self.get_client = self.create_client(GetParameters, f'{CONTROLLER_NODE}/get_parameters')
        self.set_client = self.create_client(SetParameters, f'{CONTROLLER_NODE}/set_parameters')
        self.plant_get_client = self.create_client(GetParameters, f'{PLANT_NODE}/get_parameters')
        self.sub_events = self.create_subscription(ParameterEvent, '/parameter_events', self._on_event, 100)
        self.controller_name = self.full_node_name(CONTROLLER_NODE)
        self._take_lock = threading.Lock()
        self.readback_timer = self.create_timer(READBACK_PERIOD, self._readback)
        self._pending_read = None
        self._pending_plant = None

    def full_node_name(self, name: str) -> str:
        ns = self.get_namespace().rstrip('/')
        return f'{ns}/{name}'

    # ------------------------------------------------------------------ samples
    def take(self) -> None:
        """Take every queued sample into `data` (call every TAKE_PERIOD from any one thread)."""
        if not self.context.ok() or not self._take_lock.acquire(blocking=False):
            return
        try:
            self._take_all()
        finally:
            self._take_lock.release()

    def _take_all(self) -> None:
        # Raw CDR, decoded per batch with the bag decoders (numpy views at each field's offset):
        # making 2,000 Python message objects a second was ~36 % of the scope's CPU.
        data = self.data
        encoders, states = self._take_raw(self.sub_encoder), self._take_raw(self.sub_state)
        if encoders:
            e = decode_encoder(encoders, in_order=True)
            stamps = (e['stamp'] * 1e-9).tolist()
            for sample, stamp, counts in zip(e['sample'].tolist(), stamps, e['counts'].tolist()):
                data.on_encoder(sample, stamp, counts)
            self.taken['encoder'] += len(stamps)
            self.dropped['encoder'] += e['odd']
        if states:
            s = decode_state(states, in_order=True)
            stamps = (s['stamp'] * 1e-9).tolist()
            for sample, stamp, commanded, voltage, current, stop in zip(
                    s['sample'].tolist(), stamps, s['commanded_voltage'].tolist(), s['voltage'].tolist(),
                    s['current'].tolist(), s['at_end_stop'].any(axis=1).tolist()):
                data.on_state(sample, stamp, commanded, voltage, current, stop)
            self.taken['plant_state'] += len(stamps)
            self.dropped['plant_state'] += s['odd']

    @staticmethod
    def _take_raw(sub) -> list[bytes]:
        out = []
        with sub.handle:
            while (got := sub.handle.take_message(sub.msg_type, True)) is not None:
                out.append(got[0])
        return out

    # ------------------------------------------------------------------ parameters
    def _on_event(self, msg: ParameterEvent) -> None:
        if msg.node != self.controller_name:
            return
        self.events_seen += 1
        values = {p.name: parameter_value_to_python(p.value) for p in list(msg.new_parameters) + list(msg.changed_parameters)}
        if not values:
            return
        with self._lock:
            self.controller.update(values)
        if 'setpoint' in values:
            stamp = msg.stamp.sec + 1e-9 * msg.stamp.nanosec
            self.data.set_setpoint(values['setpoint'], self._run_time(stamp))

    def _run_time(self, stamp: float) -> float | None:
        """Run time (s since sample 0) of a stamp of the graph's clock, from the latest sample."""
        d = self.data
        if stamp <= 0 or not math.isfinite(d.latest_wall) or d.latest_t == -math.inf:
            return None
        return d.latest_t + (stamp - d.latest_wall)

    def _readback(self) -> None:
        if self._pending_plant is None and not self.plant and self.plant_get_client.service_is_ready():
            self._pending_plant = self.plant_get_client.call_async(GetParameters.Request(names=list(PLANT_PARAMETERS)))
            self._pending_plant.add_done_callback(self._on_plant)
        if self._pending_read is None and self.get_client.service_is_ready():
            self._pending_read = self.read_controller()

    def read_controller(self):
        """Ask the controller for its parameters; the future's result also updates `controller`."""
        fut = self.get_client.call_async(GetParameters.Request(names=list(CONTROLLER_PARAMETERS)))
        fut.add_done_callback(self._on_readback)
        return fut

    def _on_readback(self, fut) -> None:
        self._pending_read = None
        try:
            values = [parameter_value_to_python(v) for v in fut.result().values]
        except Exception:   # the controller went away mid-call
            return
        if len(values) != len(CONTROLLER_PARAMETERS):
            return
        got = dict(zip(CONTROLLER_PARAMETERS, values))
        with self._lock:
            self.controller.update(got)
            self.controller_seen = time.monotonic()
        if isinstance(got.get('setpoint'), float):
            self.data.set_setpoint(got['setpoint'])

    def _on_plant(self, fut) -> None:
        self._pending_plant = None
        try:
            values = [parameter_value_to_python(v) for v in fut.result().values]
        except Exception:
            return
        got = dict(zip(PLANT_PARAMETERS, values))
        if any(v is None for v in got.values()):
            return
        with self.data.lock:
            self.data.plant_rate = float(got['rate'])
            self.data.limits = Limits(voltage_limit=float(got['voltage_limit']),
                                      max_current=float(got['max_current']),
                                      encoder_resolution=float(got['encoder_resolution']))
        with self._lock:
            self.plant = got

    def set_parameter(self, name: str, value: float, done) -> None:
        """SetParameters on the controller; done(ok, reason) is called from the ROS thread.

        The controller's own validation decides: a refused value comes back with its reason
        and the controller keeps the old value. After the answer the parameters are read back.
        """
        if name not in SETTABLE:
            done(False, f'{name} cannot be set from the scope (only {", ".join(SETTABLE)})')
            return
        if not self.set_client.service_is_ready():
            done(False, f'no controller {self.controller_name} on this domain')
            return
        request = SetParameters.Request(parameters=[Parameter(name, Parameter.Type.DOUBLE, float(value)).to_parameter_msg()])
        fut = self.set_client.call_async(request)

        def answered(f):
            try:
                result = f.result().results[0]
                ok, reason = bool(result.successful), result.reason
            except Exception as exc:   # the controller went away mid-call
                ok, reason = False, f'no answer from the controller ({type(exc).__name__})'
            self.read_controller()
            done(ok, reason)
        fut.add_done_callback(answered)

    def snapshot(self) -> tuple[dict, float | None, dict]:
        with self._lock:
            return dict(self.controller), self.controller_seen, dict(self.plant)

    def destroy_node(self):
        self.sample_node.destroy_node()
        super().destroy_node()


def _never(msg) -> None:   # the sample subscriptions' callback: never run (nothing spins them)
    pass


class RosThread:
    """rclpy on a context of its own, the scope node spun in a daemon thread until stop()."""

    def __init__(self, data: ScopeData, *, domain_id: int, namespace: str = ''):
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = ScopeNode(data, namespace=namespace, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, name='scope-ros', daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5.0)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
