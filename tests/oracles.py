"""Test oracles: independent reference implementations the harness's own code is checked against.

* ``simulate_impulses_stepwise``: the impulse tests one input after another in a Python
  loop of ``mj_forward`` / ``mj_step``, the reference of the rollout path
  (``harness.sim.impulse.simulate_impulses``; ``tests/harness/sim/test_impulse.py`` checks the two bitwise).
* ``simulate_linear``: the closed loop of ``harness.sim.closed_loop.simulate`` on the
  ZOH-discretized linear truth, drawing the same noise (``tests/harness/sim/test_closed_loop.py``).

Neither is used by the harness; they live with the tests that need them
(``benchmarks/bench_impulse.py`` times the stepwise path too).
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from harness.cancel import CancelToken
from harness.sim.closed_loop import DEFAULT_BLOCK_TICKS, DiscreteController, NoiseSource
from harness.sim.impulse import CANCEL_CHECK_SAMPLES, PULSE_N, n_samples
from harness.sim.plant import Plant, modal_damping
from harness.sim.timing import steps_per_period


def simulate_impulses_stepwise(plant: Plant, *, sample_rate_hz: float, duration_s: float,
                               progress: Callable[[str], None] | None = None,
                               cancel: CancelToken | None = None) -> np.ndarray:
    """The reference of ``harness.sim.impulse.simulate_impulses``: one input after another, a loop per sample.

    Per sample k: ``mj_forward`` (so that ``sensordata`` belongs to the current
    state; after ``mj_step`` it lags one physics step), read the sensors, set the
    pulse (1 N for k = 0, else 0), ``mj_step(nstep=n_sub)``. Not used by the
    harness; ``tests/harness/sim/test_impulse.py`` and ``benchmarks/bench_impulse.py``
    compare ``harness.sim.impulse.simulate_impulses`` with it.

    Parameters
    ----------
    plant : the MuJoCo truss.
    sample_rate_hz : sensor sample rate, Hz; the physics step must divide its period.
    duration_s : record length, s; n_t = round(duration_s * sample_rate_hz) + 1 samples.
    progress : called with a one-line message per input.
    cancel : checked before each input and every ``CANCEL_CHECK_SAMPLES`` samples.

    Returns
    -------
    (n_t, n_y, n_u) array of Markov parameters, m/s per N of the pulse.

    Raises
    ------
    harness.cancel.Cancelled : ``cancel`` was requested (no partial result is returned).
    """
    m = plant.model
    n_sub = steps_per_period("impulse.sample_rate_hz", 1.0 / sample_rate_hz, plant.timestep_s)
    n_t = n_samples(sample_rate_hz=sample_rate_hz, duration_s=duration_s)
    n_u = len(plant.actuator_ids)
    Y = np.empty((n_t, len(plant.sensor_adr), n_u))
    d = mujoco.MjData(m)
    with modal_damping(plant):
        for j, act in enumerate(plant.actuator_ids):
            mujoco.mj_resetData(m, d)
            for k in range(n_t):
                if cancel is not None and k % CANCEL_CHECK_SAMPLES == 0:
                    cancel.check()
                mujoco.mj_forward(m, d)
                Y[k, :, j] = d.sensordata[plant.sensor_adr]
                d.ctrl[act] = PULSE_N if k == 0 else 0.0
                mujoco.mj_step(m, d, nstep=n_sub)
            if progress:
                progress(f"impulse test {j + 1}/{n_u}: input {plant.truss.actuator_names[j]}, "
                         f"{n_t} samples, {(n_t - 1) * n_sub} physics steps")
    return Y


def simulate_linear(a_d: np.ndarray, b_d: np.ndarray, c_y: np.ndarray, controller: DiscreteController,
                    noise: NoiseSource, *, n_ticks: int, block_ticks: int = DEFAULT_BLOCK_TICKS,
                    cancel: CancelToken | None = None) -> dict[str, np.ndarray]:
    """Reference: the same loop on the ZOH-discretized truth (x_{k+1} = a_d x_k + b_d (u_k + w_k), y_k = c_y x_k).

    Draws noise in the same block order as ``harness.sim.closed_loop.simulate``, so with an identically
    seeded ``NoiseSource`` both loops see the same w and v.

    Parameters
    ----------
    a_d : (n, n) state matrix of the ZOH-discretized truth, one controller period.
    b_d : (n, n_u) its input matrix, per N.
    c_y : (n_y, n) output matrix to the velocity sensors, m/s.
    controller : the discrete controller (its period is the step of ``a_d``).
    noise : the w and v source.
    n_ticks : ticks to simulate from rest.
    block_ticks : ticks per noise draw (as ``simulate``, for the same sequences).
    cancel : checked before each block.

    Returns
    -------
    ``{"u", "y", "z", "w", "v"}``: (n_ticks, width) arrays, time first.

    Raises
    ------
    harness.cancel.Cancelled : ``cancel`` was requested.
    """
    rows = np.asarray(controller.feedback_rows)
    x = np.zeros(a_d.shape[0])
    xc = np.zeros(controller.a.shape[0])
    out = {k: [] for k in ("u", "y", "z", "w", "v")}
    done = 0
    while done < n_ticks:
        if cancel is not None:
            cancel.check()
        n = min(block_ticks, n_ticks - done)
        w, v = noise.draw(n)
        for k in range(n):
            y = c_y @ x
            z = y[rows] + v[k]
            u = controller.c @ xc + controller.d @ z
            xc = controller.a @ xc + controller.b @ z
            x = a_d @ x + b_d @ (u + w[k])
            for key, val in (("u", u), ("y", y), ("z", z), ("w", w[k]), ("v", v[k])):
                out[key].append(val)
        done += n
    return {k: np.array(v) for k, v in out.items()}
