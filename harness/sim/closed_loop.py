"""A discrete-time ROM controller against the MuJoCo truss, with process and sensor noise.

Timing, per controller tick k (period T_c, an integer multiple n_sub of the physics step h):

1. The sensors give the exact velocities at t_k = k T_c: the truss's sensors are
   jointvel sensors, whose reading is exactly ``qvel`` at their DOF, so they are read
   from the state (``sensordata`` after ``mj_step`` would lag one physics step, and an
   ``mj_forward`` per tick only to refresh it costs ~2.5 % of the loop; RK4's
   ``mj_step`` begins with its own).
2. Measurement z_k = (feedback rows of the sensors) + v_k, v_k ~ N(0, V / T_c).
3. Controller: u_k = C_k x_k + D_k z_k, then x_{k+1} = A_k x_k + B_k z_k.
   With D_k != 0 the control uses the measurement of the same tick (no
   computational delay); the controller design decides (``moms.lqg``).
   A computational delay is part of the controller here (``moms.delay.delayed_controller``:
   its output is the force held from the previous tick). An ``ExternalController``
   (``harness.sil``) computes u_k instead, outside the process, and decides itself when its
   answer applies.
4. Actuator force over [t_k, t_k + T_c): u_k + w_k (zero-order hold), with the
   process disturbance w_k ~ N(0, W / T_c) entering at the actuators (H = B).
5. ``mj_step`` n_sub times with the modal damping callback.

The sampled white noise has the variance intensity / T_c, so that its
integrated effect over a period matches continuous white noise of intensity
W (resp. V) (Eq. 35), the standard sampled-data model.

Every block of ``block_ticks`` ticks is handed to ``on_block`` (MCAP, Rerun),
so memory stays bounded for long runs. Cancellation (``harness.cancel``) is
checked between blocks, so ``on_block`` only ever receives whole blocks.

The loop starts at rest, or from given nodal displacements and velocities and
controller state (``q0``, ``v0``, ``xi0``: e.g. a draw of the stationary
distribution). ``LinearTwin`` is the same loop on the exact linear sampled-data
model, stepped on each block's w and v, so the two are paired tick by tick
(~1 % of the MuJoCo loop's cost: 0.08 s per 20 s simulated, measured).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from harness.cancel import CancelToken
from harness.sim.plant import Plant, modal_damping
from harness.sim.timing import steps_per_period
from moms.types import StateSpace

#: Ticks per recorded block (0.5 s at 1 kHz): one MCAP message per signal per block, so the recorder's
#: fixed cost per message (checks, protobuf, MCAP records: ~0.8 ms per block of all topics, measured)
#: is spread over 500 ticks (~0.6 % of the loop instead of ~3 % at 100 ticks). Cancellation and
#: progress act between blocks: every ~0.15 s of wall time.
DEFAULT_BLOCK_TICKS = 500
#: Physics steps between cancellation checks at most (~0.3 s of CPU): with a fine physics step a
#: block of ticks is many steps, so the loop then also looks at the token inside the block.
CANCEL_CHECK_STEPS = 10_000


@dataclass(frozen=True, eq=False)
class DiscreteController:
    """x_{k+1} = a x_k + b z_k,  u_k = c x_k + d z_k  at period ``dt_s``.

    Attributes
    ----------
    a : (n_c, n_c); b : (n_c, n_z); c : (n_u, n_c); d : (n_u, n_z).
    dt_s : controller period, s.
    feedback_rows : (n_z,) sensor indices forming z.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt_s: float
    feedback_rows: np.ndarray


class ExternalController(Protocol):
    """A controller outside this loop (``harness.sil``): sent z_k each tick, it answers the u to apply.

    Per tick k: ``send(k, t_k, z_k)``, then ``applied(k)`` gives the force applied over
    [t_k, t_{k+1}) (without w_k), then the physics steps, then ``stepped(k)``. Where the
    controller's answer goes (this tick, or held for the next: a computational delay), how
    long to wait for it and what a late one means are the controller's business.
    """

    def send(self, tick: int, t_s: float, z: np.ndarray) -> None:
        """Hand over the measurement of tick ``tick`` (time ``t_s``, s; ``z`` (n_z,) m/s)."""

    def applied(self, tick: int) -> np.ndarray:
        """(n_u,) control force to apply over the tick, N."""

    def stepped(self, tick: int) -> None:
        """The physics of tick ``tick`` is done."""


@dataclass(frozen=True, eq=False)
class LoopBlock:
    """One block of closed-loop samples at the controller ticks (time first).

    t_s (n,), u (n, n_u) control force N, w (n, n_u) process disturbance N,
    v (n, n_z) sensor noise m/s, z (n, n_z) measurements m/s, y (n, n_y) all
    velocity sensors (noise-free) m/s, xhat (n, n_c) controller state,
    q (n, n_dof) nodal displacements m. ``burn_in`` is True while t < burn-in.
    """

    t_s: np.ndarray
    u: np.ndarray
    w: np.ndarray
    v: np.ndarray
    z: np.ndarray
    y: np.ndarray
    xhat: np.ndarray
    q: np.ndarray
    burn_in: bool


class NoiseSource:
    """Sampled white noise for the loop, drawn block by block from one Generator.

    w_k ~ N(0, W / T_c) (n_u,), v_k ~ N(0, V / T_c) (n_z,). Tick k takes row k
    of one standard-normal stream of width n_u + n_z (w first), so the sequences
    do not depend on how the ticks are split into blocks (burn-in boundary,
    block size): a linear reference simulation fed by an identical
    ``NoiseSource`` sees the same w and v.
    """

    def __init__(self, *, W: np.ndarray, V: np.ndarray, dt_s: float, rng: np.random.Generator):
        self._lw = np.linalg.cholesky(np.atleast_2d(W) / dt_s)
        self._lv = np.linalg.cholesky(np.atleast_2d(V) / dt_s)
        self._rng = rng

    def draw(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next ``n`` ticks of noise.

        Parameters
        ----------
        n : number of ticks.

        Returns
        -------
        w : (n, n_u) process disturbance, N; v : (n, n_z) sensor noise, m/s.
        """
        n_w = self._lw.shape[0]
        e = self._rng.standard_normal((n, n_w + self._lv.shape[0]))
        return e[:, :n_w] @ self._lw.T, e[:, n_w:] @ self._lv.T


def simulate(plant: Plant, controller: DiscreteController, noise: NoiseSource, *, n_ticks: int,
             burn_in_ticks: int = 0, block_ticks: int = DEFAULT_BLOCK_TICKS,
             on_block: Callable[[LoopBlock], None] | None = None,
             progress: Callable[[int, int], None] | None = None,
             cancel: CancelToken | None = None, q0: np.ndarray | None = None, v0: np.ndarray | None = None,
             xi0: np.ndarray | None = None, sensor_gain: np.ndarray | None = None,
             actuator_cubic_per_n2: float = 0.0, external: ExternalController | None = None) -> int:
    """Run the MuJoCo closed loop for ``burn_in_ticks + n_ticks`` ticks, from rest or from (q0, v0, xi0).

    Parameters
    ----------
    plant : the MuJoCo truss; its physics step must divide ``controller.dt_s``.
    controller : the discrete controller, period ``dt_s`` s.
    noise : the w and v source, drawn block by block.
    n_ticks : controller ticks after burn-in.
    burn_in_ticks : ticks before them (blocks flagged ``burn_in``; a block never
        straddles the boundary).
    block_ticks : ticks per block handed to ``on_block``.
    on_block : receives every block, whole, in time order.
    progress : called after each block with (ticks done, ticks in total).
    cancel : checked before each block, i.e. after the previous block was handed to
        ``on_block`` and reported to ``progress``; not after the last one (the run
        is then complete).
    q0 : (n_dof,) nodal displacements at t = 0, m (default 0: the as-built rest shape).
    v0 : (n_dof,) nodal velocities at t = 0, m/s (default 0).
    xi0 : (n_c,) controller state at tick 0 (default 0).
    sensor_gain : (n_y,) factor on each sensor's reading (default none; an injected fault,
        ``harness.sim.faults``).
    actuator_cubic_per_n2 : c of an actuator force f -> f + c f^3, 1/N^2 (default 0; an injected fault).
    external : if given, computes u instead of ``controller`` (whose a, b, c, d are then unused;
        ``dt_s`` and ``feedback_rows`` still apply); the blocks' ``xhat`` are then (n, 0): the
        controller's state is its own.

    Returns
    -------
    Number of ticks simulated, ``burn_in_ticks + n_ticks``.

    Raises
    ------
    harness.cancel.Cancelled : ``cancel`` was requested; every block simulated
        before had been handed to ``on_block`` whole, none after.
    KeyboardInterrupt : from outside (a Ctrl-C without ``signals_cancel``, or a
        second signal within it), wherever it lands; the block in progress is lost.
    """
    m = plant.model
    d = mujoco.MjData(m)
    n_sub = steps_per_period("closed_loop.controller_rate_hz", controller.dt_s, plant.timestep_s)
    rows = np.asarray(controller.feedback_rows)
    sens = plant.sensor_dof
    act = plant.actuator_ids
    ak, bk, ck, dk = controller.a, controller.b, controller.c, controller.d
    x = _initial("xi0", xi0, ak.shape[0])
    d.qpos[:] = _initial("q0", q0, m.nq)
    d.qvel[:] = _initial("v0", v0, m.nv)
    total = burn_in_ticks + n_ticks
    done = 0
    # MjData's array attributes build a new numpy view per access: take them once (~15 % of the
    # loop's own per-tick cost); the arithmetic below is unchanged, operation by operation
    qvel, qpos, ctrl = d.qvel, d.qpos, d.ctrl
    # a check inside the block only where a block is more than CANCEL_CHECK_STEPS physics steps
    inner = cancel if cancel is not None and block_ticks * n_sub > CANCEL_CHECK_STEPS else None
    every = max(1, CANCEL_CHECK_STEPS // n_sub)
    with modal_damping(plant):
        while done < total:
            if cancel is not None:
                cancel.check()
            n = min(block_ticks, total - done, burn_in_ticks - done if done < burn_in_ticks else total - done)
            w, v = noise.draw(n)
            t = (done + np.arange(n)) * controller.dt_s
            u = np.empty((n, ck.shape[0]))
            z = np.empty((n, len(rows)))
            y = np.empty((n, len(sens)))
            xs = np.empty((n, 0 if external is not None else ak.shape[0]))
            q = np.empty((n, m.nq))
            if external is not None:
                for k in range(n):  # the same operations as below, u from outside
                    if inner is not None and k % every == every - 1:
                        inner.check()
                    yk = qvel[sens]
                    if sensor_gain is not None:
                        yk = yk * sensor_gain
                    zk = yk[rows] + v[k]
                    external.send(done + k, t[k], zk)
                    y[k] = yk  # the copies while the controller computes
                    q[k] = qpos
                    z[k] = zk
                    uk = external.applied(done + k)
                    u[k] = uk
                    fk = uk + w[k]
                    if actuator_cubic_per_n2:
                        fk = fk + actuator_cubic_per_n2 * fk ** 3
                    ctrl[act] = fk
                    mujoco.mj_step(m, d, nstep=n_sub)
                    external.stepped(done + k)
            else:
                for k in range(n):
                    if inner is not None and k % every == every - 1:
                        inner.check()
                    yk = qvel[sens]
                    if sensor_gain is not None:
                        yk = yk * sensor_gain
                    y[k] = yk
                    q[k] = qpos
                    zk = yk[rows] + v[k]
                    z[k] = zk
                    xs[k] = x
                    uk = ck @ x + dk @ zk
                    u[k] = uk
                    x = ak @ x + bk @ zk
                    fk = uk + w[k]
                    if actuator_cubic_per_n2:
                        fk = fk + actuator_cubic_per_n2 * fk ** 3
                    ctrl[act] = fk
                    mujoco.mj_step(m, d, nstep=n_sub)
            if on_block is not None:
                on_block(LoopBlock(t, u, w, v, z, y, xs, q, burn_in=done < burn_in_ticks))
            done += n
            if progress is not None:
                progress(done, total)
    return done


def _initial(name: str, value: np.ndarray | None, n: int) -> np.ndarray:
    if value is None:
        return np.zeros(n)
    value = np.asarray(value, dtype=float)
    if value.shape != (n,) or not np.all(np.isfinite(value)):
        raise ValueError(f"{name} has shape {value.shape}: must be a finite ({n},) array")
    return value.copy()


class LinearTwin:
    """The exact sampled-data linear loop, stepped block by block on given noise.

    s_{k+1} = Phi s_k + Gamma e_k,  [y_k; u_k] = H s_k + J e_k,  e_k = [w_k; v_k],

    with (Phi, Gamma, H, J) the discrete closed loop of ``moms.lqg.assemble_sampled_loop``:
    s = [x(t_k); xi_k] (ZOH truth state in its coordinates, controller state), outputs
    y(t_k) (all velocity sensors, m/s) then u_k (N). Fed the w and v that MuJoCo gets
    (each ``LoopBlock``'s), it is MuJoCo's loop with the truth replaced by its exact
    linearization at rest, so the two are paired sample by sample.

    Parameters
    ----------
    loop : discrete StateSpace, a (n_s, n_s), b (n_s, n_u + n_z), c (n_y + n_u, n_s),
        d (n_y + n_u, n_u + n_z).
    n_y : number of velocity outputs (the first n_y rows of ``loop.c``).
    s0 : (n_s,) state at tick 0 (default 0: rest).
    """

    def __init__(self, loop: StateSpace, *, n_y: int, s0: np.ndarray | None = None) -> None:
        self._phi, self._gamma, self._h, self._j = loop.a, loop.b, loop.c, loop.d
        self._n_y = n_y
        self._s = _initial("s0", s0, loop.a.shape[0])

    @property
    def state(self) -> np.ndarray:
        """(n_s,) state of the next tick."""
        return self._s.copy()

    def step(self, w: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance over one block of ticks.

        Parameters
        ----------
        w : (n, n_u) process disturbance at the ticks, N.
        v : (n, n_z) sensor noise at the ticks, m/s.

        Returns
        -------
        y : (n, n_y) velocity sensors at the ticks, m/s; u : (n, n_u) control forces, N.
        """
        e = np.hstack([w, v])
        drive = e @ self._gamma.T
        states = np.empty((len(e), self._s.size))
        s, phi = self._s, self._phi
        for k in range(len(e)):
            states[k] = s
            s = phi @ s + drive[k]
        self._s = s
        out = states @ self._h.T + e @ self._j.T
        return out[:, :self._n_y], out[:, self._n_y:]
