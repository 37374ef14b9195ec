"""``interferometer_node``: the simulated three-head laser interferometer (virtual machine).

Publishes ``joint_states`` (leg_1..3 readings in m, leg rates in m/s, stamp = sample
time) at ``rate_hz`` and moves the simulated platform towards the last point on
``target/accepted`` at ``simulator.max_speed``. The true geometry (nominal plus
deviations drawn once from the tolerances with ``simulator.seed``, or the nominal one,
or given explicitly by ``simulator.true.*``) is unknown to every other node.

Timing: sample times lie on an exact grid ``t_k = t_0 + k / rate_hz`` (integer
nanoseconds, no accumulated drift). A wall timer with period ``1 / rate_hz`` wakes the
node; each wake publishes every sample whose time has come (catch-up), so a late
wake-up produces a short burst with correct stamps instead of lost or drifting
samples. More than one second behind, the backlog is dropped and counted
(``samples_skipped``).

Batched mode (``block.size`` > 0): each wake publishes every complete block of
``block.size`` samples on ``joint_states_block`` (sensor_msgs/PointCloud2, fields
t l1 l2 l3 valid, see ``batch``), and every ``block.decimation``-th sample (0 = none)
also as a JointState on ``joint_states``, so the per-sample topics stay available at
``rate_hz / block.decimation``. Up to 10 MHz is allowed in this mode (per-sample mode
is limited to 10 kHz).

Probing: ``probe/accepted`` requests (``nodes.probing``) are executed point by point
on :class:`~cmm_ros.core.simulation.probing.ProbingMachine` against the TRUE
``simulator.workpiece`` with the ``probe.*`` touch probe; one ``probe/trigger`` row per
point (stamp = the latched sample's), counted on ``/diagnostics`` (``probe_*``).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState, PointCloud2

from ..core.model.config import CmmConfig
from ..core.model.geometry import Geometry
from ..core.model.guard import GuardLimits, WorkspaceGuard
from ..core.model.kinematics import physical_lengths
from ..core.model.machines import draw_true_geometry
from ..core.simulation.probing import (
    OUTCOMES,
    ProbingMachine,
    ProbingRequest,
    ProbingWorld,
    TriggerEvent,
    WorkpieceWorld,
)
from ..core.simulation.simulator import PICOMETRE, BeamSettings, Samples, VirtualMachine
from ..wire import shown
from . import diagnostics as diag
from .batch import BlockError, pack_legs_cdr
from .messages import joint_state, point_from_msg
from .node_base import StackNode
from .params import NodeParameters, ParamSpec, geometry_specs, workpiece_parameter
from .probing import check_probe, touch_probe, trigger_message, unpack_request
from .qos import DEFAULT_DEPTH, command_qos, data_qos
from .runner import node_main

__all__ = ['InterferometerNode', 'main', 'node_specs']

NAME = 'interferometer_node'
#: What ``interferometer_node --help`` says it does.
DESCRIPTION = 'Simulated 3-head laser interferometer of the tripod CMM.'

#: A jump of the node (wall) clock against the steady clock larger than this is a step.
CLOCK_STEP_NS = 50_000_000
#: How long after a clock step the status stays WARN, s (steady clock).
CLOCK_STEP_WARN_S = 10.0

#: Highest ``rate_hz`` of the per-sample mode (one message per sample).
MAX_PER_SAMPLE_RATE = 10000.0


def node_specs(nominal: Geometry | None = None) -> list[ParamSpec]:
    """This node's own parameters."""
    nominal = nominal if nominal is not None else Geometry()
    return [
        ParamSpec('rate_hz', 1000.0, 'sample rate (per-sample mode: at most 10 kHz)', 'Hz',
                  1.0, 1e7, read_only=True),
        ParamSpec('block.size', 0, 'samples per joint_states_block message (0 = per-sample '
                  'mode: one JointState per sample)', '', 0, 1_000_000, read_only=True),
        ParamSpec('block.decimation', 0, 'in block mode, every Nth sample also on '
                  'joint_states (0 = none)', '', 0, 100_000_000, read_only=True),
        ParamSpec('max_samples', 0, 'stop publishing after this many sample periods '
                  '(published + skipped; 0 = never): exact counts for tests and benchmarks',
                  '', 0, 2**62, read_only=True,
                  doc='Then `state` on /diagnostics becomes `done`.'),
        ParamSpec('wait_for_subscribers', 0, 'start the sample clock only once the data '
                  'topic (joint_states, or joint_states_block in block mode) has this many '
                  'matched subscriptions (0 = at once): no sample is published unheard',
                  '', 0, 1000, read_only=True,
                  doc='Until then /diagnostics says `state: waiting_for_subscribers`.'),
        ParamSpec('qos.block_depth', 100, 'history depth of joint_states_block (RELIABLE; '
                  'blocks)', '', 1, 10000, read_only=True),
        ParamSpec('hardware_id', 'cmm-sim-interferometer', 'hardware_id in /diagnostics',
                  read_only=True),
        ParamSpec('qos.depth', DEFAULT_DEPTH, 'history depth of joint_states (RELIABLE)', '',
                  1, 100000, read_only=True),
        ParamSpec('simulator.seed', 0, 'seed of the true geometry, noise and beam events', '',
                  0, 2**31 - 1, read_only=True),
        ParamSpec('simulator.true_geometry', 'drawn',
                  'drawn: nominal + uniform deviations within the tolerances; nominal; '
                  'explicit: simulator.true.*', read_only=True,
                  choices=('drawn', 'nominal', 'explicit'),
                  doc='Drawn: a uniform deviation within +-eps of every parameter and of the '
                      'leg zero offsets (`core.simulation.simulator.draw_true_geometry`).'),
        *[ParamSpec(s.name, s.default, s.description, s.unit, s.low, s.high, read_only=True)
          for s in geometry_specs('simulator.true.', nominal,
                                  'true geometry (simulator.true_geometry = explicit)')],
        ParamSpec('simulator.initial_position', [0.0, 0.0, 0.4],
                  'true probe position at start', 'm', -10.0, 10.0, read_only=True,
                  doc='Must be reachable with the true geometry.'),
        ParamSpec('simulator.max_speed', 0.05, 'platform speed towards the target', 'm/s',
                  1e-6, 1.0),
        ParamSpec('simulator.noise_sigma', 1e-9, 'white noise per reading (1 sigma)', 'm',
                  0.0, 1e-6),
        ParamSpec('simulator.quantum', PICOMETRE, 'reading resolution', 'm', 1e-15, 1e-6),
        ParamSpec('simulator.beam.rate', 0.0,
                  'beam interruptions per second, all heads (0 = none)', '1/s', 0.0, 100.0),
        ParamSpec('simulator.beam.duration', 0.01, 'length of one interruption', 's',
                  1e-4, 10.0),
        ParamSpec('simulator.workpiece', '', 'workpiece YAML on the table (its TRUE surfaces, '
                  'form error included, are what probe/accepted requests touch); empty = none',
                  read_only=True,
                  doc='`cmm_ros.core.measure.workpiece.load_workpiece`; an unreadable or '
                      'invalid file stops the node at start (exit 2, one line).'),
    ]


def _true_geometry(values: Mapping[str, Any], config: CmmConfig) -> Geometry:
    mode = values['simulator.true_geometry']
    nominal = config.geometry
    if mode == 'nominal':
        return nominal.with_changes(name=f'{nominal.name}-true')
    if mode == 'explicit':
        prefix = 'simulator.true.'
        data = {k[len(prefix):]: v for k, v in values.items() if k.startswith(prefix)}
        return Geometry.from_dict(data, base=nominal, name='explicit-true')
    rng = np.random.default_rng(int(values['simulator.seed']))
    return draw_true_geometry(nominal, config.tolerances, rng)


def _check(values: Mapping[str, Any], config: CmmConfig) -> None:
    rate = float(values['rate_hz'])
    if int(values['block.size']) == 0 and rate > MAX_PER_SAMPLE_RATE:
        raise ValueError(f'rate_hz ({rate:g} Hz) must be <= {MAX_PER_SAMPLE_RATE:g} Hz in '
                         'per-sample mode (block.size = 0); use block.size > 0 above')
    true = _true_geometry(values, config)
    pos = np.asarray(values['simulator.initial_position'], dtype=float)
    a, b = true.joint_offsets()
    legs = physical_lengths(pos.reshape(1, 3), a, b)[0]
    if not (pos[2] > 0 and ((legs >= true.l_min) & (legs <= true.l_max)).all()):
        raise ValueError(f'simulator.initial_position {pos.tolist()} m is not reachable '
                         f'(legs {legs.tolist()} m, range [{true.l_min}, {true.l_max}] m)')
    workpiece_parameter('simulator.workpiece', str(values['simulator.workpiece']))
    check_probe(values)


class InterferometerNode(StackNode):
    """Simulated driver; see the module docstring (and :class:`.StackNode` for the
    construction)."""

    def __init__(self, node_name: str = NAME, **kwargs: Any):
        super().__init__(node_name, node_specs(), check=_check, on_change=self._apply_live,
                         **kwargs)
        v = self.params.values
        self.rate_hz = float(v['rate_hz'])
        self.seed = int(v['simulator.seed'])
        self.true_geometry = _true_geometry(v, self.params.config)
        self.machine = VirtualMachine(
            self.true_geometry, np.random.default_rng([self.seed, 1]),
            position=v['simulator.initial_position'], max_speed=v['simulator.max_speed'],
            noise_sigma=v['simulator.noise_sigma'], quantum=v['simulator.quantum'],
            beam=BeamSettings(v['simulator.beam.rate'], v['simulator.beam.duration']))
        self._pub = self.create_publisher(JointState, 'joint_states', data_qos(v['qos.depth']))
        self._out = joint_state(0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.block_size = int(v['block.size'])
        self.decimation = int(v['block.decimation'])
        self.blocks_published = 0
        self.max_samples = int(v['max_samples'])
        self._wait_subscribers = int(v['wait_for_subscribers'])
        self._pub_block = None
        if self.block_size:
            self._pub_block = self.create_publisher(PointCloud2, 'joint_states_block',
                                                    data_qos(v['qos.block_depth']))
        self._check_guard = self._target_guard(self.params)
        #: targets taken, and those refused (:meth:`_refuse_target`)
        self.targets = 0
        self.targets_ignored = 0
        self._sub = self.create_subscription(PointStamped, 'target/accepted', self._on_target,
                                             command_qos())
        self._setup_probing(v)
        # Sample clock: steady (monotonic) time since t_0; stamps t_0 + k / rate_hz on the
        # node clock's epoch. A wall-clock step neither stops nor floods the stream: it is
        # detected, counted (clock_steps) and shown as WARN. With use_sim_time the node
        # clock is the replay's /clock and is followed as it is.
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        self._start_clock()
        self.clock_steps = 0
        self._clock_warn_until = 0.0   # steady time until which the status says WARN
        self.last_clock_step_s = 0.0
        self._next_k = 0
        self._max_burst = max(1, int(math.ceil(self.rate_hz)))
        if self.block_size:  # whole blocks, about one second of them
            self._max_burst = self.block_size * max(1, self._max_burst // self.block_size)
        self.samples_skipped = 0
        #: Stamp (ns) of the last sample published; every period up to it is published
        #: or counted in samples_skipped (0 before the first).
        self.last_stamp_ns = 0
        self.samples_invalid = 0
        self._interruptions_seen = 0
        self.diagnostics = diag.Diagnostics(self, v['hardware_id'], self._status,
                                            configured_rate=self.rate_hz)
        period = (self.block_size or 1) / self.rate_hz
        self._timer: Any = self.create_timer(period, self._tick_block if self.block_size
                                        else self._tick)
        out = self._pub_block if self._pub_block is not None else self._pub
        self.get_logger().info(
            f'ready: {self._sub.topic_name} -> {out.topic_name} at '
            f'{self.rate_hz:g} Hz; true geometry '
            f'{v["simulator.true_geometry"]} (seed {self.seed})')

    def destroy_node(self) -> None:
        self.get_logger().info(
            f'shutdown: {self.diagnostics.count} samples published, {self.samples_skipped} '
            f'skipped, {self.samples_invalid} invalid, {self.targets} target(s) taken, '
            f'{self.targets_ignored} refused, {self.clock_steps} clock step(s)')
        super().destroy_node()

    def stop(self) -> None:
        """Stop publishing (idempotent): the sample timer is destroyed, the node stays up.

        Samples already published are still delivered; callers drain their executors
        afterwards. Diagnostics and target handling keep running.
        """
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    @property
    def stopped(self) -> bool:
        """True once :meth:`stop` has been called."""
        return self._timer is None

    @staticmethod
    def _target_guard(params: NodeParameters) -> WorkspaceGuard:
        """The guard's geometric checks with this node's nominal geometry (no sigma limit)."""
        return WorkspaceGuard(params.config, GuardLimits(sigma_max=sys.float_info.max))

    # ------------------------------------------------------------------ probing
    def _setup_probing(self, v: Mapping[str, Any]) -> None:
        """Workpiece, touch probe and the probing machine; ``probe/accepted`` in,
        ``probe/trigger`` out (``core.simulation.probing``)."""
        self.workpiece = workpiece_parameter('simulator.workpiece', str(v['simulator.workpiece']))
        world: ProbingWorld | None = (WorkpieceWorld(self.workpiece)
                                      if self.workpiece is not None else None)
        self.prober: ProbingMachine | None = None
        self.probing_error = ''
        try:
            probe = touch_probe(v)
        except (ImportError, ValueError) as exc:  # refused per request, said on /diagnostics
            self.probing_error = f'no touch probe: {exc}'
        else:
            self.prober = ProbingMachine(
                self.machine, probe, world=world, rng=np.random.default_rng([self.seed, 2]),
                reachable=lambda pts: self._check_guard.evaluate(pts).accepted,
                travel_speed=float(v['simulator.max_speed']))
        self.probe_requests_invalid = 0
        self._pub_trigger = self.create_publisher(PointCloud2, 'probe/trigger',
                                                  data_qos(v['qos.depth']))
        self._sub_probe = self.create_subscription(PointCloud2, 'probe/accepted',
                                                   self._on_probe_accepted, command_qos())

    def _on_probe_accepted(self, msg: PointCloud2) -> None:
        """Queue an accepted probing request (executed point by point from the tick)."""
        try:
            stamp, points, normals = unpack_request(msg)
            if msg.header.frame_id != 'cmm_frame':
                raise ValueError(f'frame {shown(msg.header.frame_id)}, expected cmm_frame')
        except (BlockError, ValueError) as exc:
            self.probe_requests_invalid += 1
            self._refuse_target('invalid_probe_request', str(exc))
            return
        request = ProbingRequest(stamp, points, normals, self._now_s())
        if self.prober is None:
            self.get_logger().error(f'probing request refused: {self.probing_error}')
            t = request.submitted
            for i in range(len(points)):
                self._pub_trigger.publish(trigger_message(
                    self._t0_ns + round(t * 1e9),
                    TriggerEvent(stamp, i, OUTCOMES.index('refused'), np.full(3, np.nan),
                                 -normals[i], t)))
            return
        self.prober.submit(request)

    def _sample(self, k: np.ndarray, stamps_ns: np.ndarray) -> Samples:
        """Samples ``k`` (grid indices) of the machine, probing included; publishes the
        trigger rows they latched (stamp = the latched sample's stamp)."""
        times = k / self.rate_hz
        if self.prober is None:
            return self.machine.sample(times)
        samples, events = self.prober.sample(times)
        for e in events:
            stamp = (int(stamps_ns[e.sample]) if e.sample >= 0
                     else self._t0_ns + round(e.time * 1e9))
            self._pub_trigger.publish(trigger_message(stamp, e))
        return samples

    # ------------------------------------------------------------------ callbacks
    def _apply_live(self, params: NodeParameters) -> None:
        v = params.values
        m = self.machine
        t = self._now_s()
        if self.prober is not None:  # transits of the next probing requests
            self.prober.travel_speed = float(v['simulator.max_speed'])
        if self.prober is None or not self.prober.busy:  # a probing move keeps its speed
            m.set_target(m.target, t)  # freeze the current segment before changing speed
            m.max_speed = float(v['simulator.max_speed'])
        m.noise_sigma = float(v['simulator.noise_sigma'])
        m.quantum = float(v['simulator.quantum'])
        m.beam = BeamSettings(v['simulator.beam.rate'], v['simulator.beam.duration'])
        self._check_guard = self._target_guard(params)

    def _start_clock(self) -> None:
        """t_0 now: the stamp epoch on the node clock and the steady reference."""
        self._t0_ns = self.get_clock().now().nanoseconds
        self._t0_mono_ns = time.monotonic_ns()
        self._wall_offset_ns = 0

    def _elapsed_ns(self) -> int:
        """Nanoseconds since t_0 on the sample clock (steady unless use_sim_time); a jump
        of the node clock against it of more than 50 ms is a clock step, counted."""
        wall = self.get_clock().now().nanoseconds - self._t0_ns
        if self._sim_time:
            return wall
        steady = time.monotonic_ns() - self._t0_mono_ns
        offset = wall - steady
        if abs(offset - self._wall_offset_ns) > CLOCK_STEP_NS:
            self.clock_steps += 1
            self.last_clock_step_s = (offset - self._wall_offset_ns) * 1e-9
            self._wall_offset_ns = offset
            self._clock_warn_until = time.monotonic() + CLOCK_STEP_WARN_S
            self.get_logger().warning(
                f'wall clock stepped {self.last_clock_step_s:+.3f} s against the steady '
                'clock: samples go on at the configured rate, stamped on the steady clock '
                f'from t_0 ({self.clock_steps} step(s) so far)', throttle_duration_sec=1.0)
        return steady

    def _now_s(self) -> float:
        """Current time on the sample clock, s since t_0, never before the last sample."""
        now = self._elapsed_ns() * 1e-9
        return max(now, (self._next_k - 1) / self.rate_hz)

    def _refuse_target(self, reason: str, detail: str) -> None:
        self.targets_ignored += 1
        self.diagnostics.refuse(reason, detail)
        self.get_logger().warning(f'target refused: {reason}: {detail}',
                                  throttle_duration_sec=1.0)

    def _on_target(self, msg: PointStamped) -> None:
        """Defence in depth: re-check what the guard accepted before moving.

        finite, ``cmm_frame``, inside the frame triangle, z > 0 and every leg within
        [l_min, l_max] by inverse kinematics with the nominal geometry: the
        :class:`~cmm_ros.core.model.guard.WorkspaceGuard` checks without the sigma and cone
        limits (those are the guard's policy, not the machine's). A refused target is
        counted by reason (``rejected.<reason>`` on /diagnostics) and the machine keeps
        its current target.
        """
        if self.prober is not None and self.prober.busy:
            self._refuse_target('busy_probing', 'a probing request is being executed')
            return
        point = point_from_msg(msg)
        decision = self._check_guard.decide(point, msg.header.frame_id)
        if not decision.accepted and decision.reason in ('invalid', 'wrong_frame',
                                                         'outside_frame', 'unreachable'):
            numbers = ', '.join(f'{k}={v:.6g}' for k, v in decision.values.items()
                                if math.isfinite(v))
            where = f'frame {shown(msg.header.frame_id)}' if decision.reason == 'wrong_frame' \
                else numbers
            self._refuse_target(decision.reason, f'not moving to the target ({where})')
            return
        try:
            self.machine.set_target(point, self._now_s())
        except ValueError as exc:
            self._refuse_target('unreachable', str(exc))
            return
        self.targets += 1

    def _due(self, whole: int = 1) -> int:
        """Samples due now (a multiple of ``whole``), after the subscriber gate and budget.

        Counts as ``samples_skipped`` what exceeds one burst (about 1 s of samples: the
        node was starved), so that every sample period is published or counted.
        """
        if self._wait_subscribers:  # the sample clock starts when the chain is there
            pub = self._pub_block if self._pub_block is not None else self._pub
            self._start_clock()
            if pub.get_subscription_count() < self._wait_subscribers:
                return 0
            self._wait_subscribers = 0
        elapsed_ns = self._elapsed_ns()
        due = int(elapsed_ns * self.rate_hz // 1_000_000_000) + 1  # samples with t_k <= now
        if self.max_samples:
            due = min(due, self.max_samples)
        n = (due - self._next_k) // whole * whole
        if n > self._max_burst:
            skip = n - self._max_burst
            self.samples_skipped += skip
            self._next_k += skip
            n = self._max_burst
        return max(n, 0)

    def _stamps(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices and stamps (ns) of the next ``n`` samples; advances the sample counter."""
        k = np.arange(self._next_k, self._next_k + n)
        self._next_k += n
        stamps = self._t0_ns + np.round(k * (1e9 / self.rate_hz)).astype(np.int64)
        self.last_stamp_ns = int(stamps[-1])
        return k, stamps

    def _tick(self) -> None:
        n = self._due()
        if n <= 0:
            return
        k, stamps_ns = self._stamps(n)
        samples = self._sample(k, stamps_ns)
        self.samples_invalid += int((~samples.beam_ok.all(axis=1)).sum())
        publish = self._pub.publish
        # one JointState of this node, refilled per sample: publish() serializes
        # synchronously, and a fresh message (nested constructors) costs more than the
        # rest of the sample
        msg = self._out
        st = msg.header.stamp
        legs = samples.legs.tolist()
        vel = samples.velocities.tolist()
        for i, ns in enumerate(stamps_ns.tolist()):
            st.sec, st.nanosec = divmod(ns, 1_000_000_000)
            msg.position = legs[i]
            msg.velocity = vel[i]
            publish(msg)
        self.diagnostics.count += n

    def _tick_block(self) -> None:
        pub = self._pub_block
        assert pub is not None
        bs = self.block_size
        n = self._due(whole=bs)  # whole blocks only
        if n <= 0:
            return
        for _ in range(n // bs):
            k, stamps_ns = self._stamps(bs)
            samples = self._sample(k, stamps_ns)
            ok = np.asarray(samples.beam_ok.all(axis=1), dtype=np.bool_)
            self.samples_invalid += int(bs - np.count_nonzero(ok))
            pub.publish(pack_legs_cdr(stamps_ns, samples.legs, ok))  # CDR, sent as it is
            self.blocks_published += 1
            if self.decimation:
                for i in np.flatnonzero(k % self.decimation == 0):
                    self._pub.publish(joint_state(int(stamps_ns[i]), samples.legs[i],
                                                  samples.velocities[i]))
        self.diagnostics.count += n

    @property
    def state(self) -> str:
        """``waiting_for_subscribers``, ``publishing``, ``done`` (budget spent) or ``stopped``."""
        if self._timer is None:
            return 'stopped'
        if self._wait_subscribers:
            return 'waiting_for_subscribers'
        if self.max_samples and self._next_k >= self.max_samples:
            return 'done'
        return 'publishing'

    def _status(self) -> tuple[int, str, dict[str, Any]]:
        m = self.machine
        new_interruptions = m.interruptions - self._interruptions_seen
        self._interruptions_seen = m.interruptions
        level, message = diag.OK, 'ok'
        if new_interruptions:
            level, message = diag.WARN, f'{new_interruptions} beam interruption(s)'
        rate = self.diagnostics.rate
        if rate < 0.9 * self.rate_hz and self.diagnostics.count > self.rate_hz:
            level, message = diag.WARN, f'rate {rate:.1f} Hz below configured {self.rate_hz:g} Hz'
        if self.clock_steps and time.monotonic() < self._clock_warn_until:
            level, message = diag.WARN, (f'wall clock stepped {self.last_clock_step_s:+.3f} s; '
                                         'sampling on the steady clock')
        tgt = m.target
        return level, message, {
            'state': self.state,
            'samples_published': self.diagnostics.count,
            'samples_invalid': self.samples_invalid,
            'samples_skipped': self.samples_skipped,
            'clock_steps': self.clock_steps,
            'last_clock_step_s': self.last_clock_step_s,
            'joint_states_subscribers': self._pub.get_subscription_count(),
            'last_stamp_ns': self.last_stamp_ns,
            'block_size': self.block_size,
            'blocks_published': self.blocks_published,
            'beam_interruptions': m.interruptions,
            'targets_received': self.targets,
            'targets_ignored': self.targets_ignored,
            'target_x': float(tgt[0]), 'target_y': float(tgt[1]), 'target_z': float(tgt[2]),
            'simulator_seed': self.seed,
            **self.probing_status(),
            'true_geometry': self.params.values['simulator.true_geometry'],
            **self.params.diagnostic_values(),
        }


    def probing_status(self) -> dict[str, Any]:
        """Probing counts for /diagnostics (``probe_*`` keys)."""
        p = self.prober
        out: dict[str, Any] = {
            'workpiece': '' if self.workpiece is None else str(self.workpiece.name),
            'probe_requests_invalid': self.probe_requests_invalid,
            'probing_error': self.probing_error}
        if p is None:
            return out
        out.update({'probe_state': 'probing' if p.busy else 'idle',
                    'probe_requests_received': p.requests_received,
                    'probe_requests_done': p.requests_done,
                    'probe_requests_queued': p.queued,
                    'probe_contacts': p.counts['contact'],
                    'probe_misses': p.counts['surface_not_found'],
                    'probe_collisions': p.counts['collision'],
                    'probe_refused': p.counts['refused'],
                    'probe_lifted_transits': p.lifted_transits})
        return out


#: Console script ``interferometer_node``.
main = node_main(InterferometerNode, NAME, DESCRIPTION)


if __name__ == '__main__':
    raise SystemExit(main())
