"""Impulse tests on the MuJoCo truss -> Markov parameters, plus seeded measurement noise.

Convention (the same as ``moms.discretize``): on input j a *unit-sample pulse*,
u_j = 1 N held over the first sample period [0, dt) and 0 after (ZOH), all
other inputs 0, the structure at rest at t = 0. Every sensor is read at
t_k = k dt, k = 0 .. n_t - 1, from the state after k n_sub physics steps
(n_sub = dt / h). Then Y[k, :, j] is exactly the k-th Markov parameter of the
ZOH discretization: Y_0 = D = 0 (velocity outputs), Y_k = C A_d^(k-1) B_d.

Two implementations of that one convention, giving the same bits:

* ``simulate_impulses`` (the harness's): all inputs in ``mujoco.rollout`` calls,
  one rollout per input, on a pool of C threads (one ``MjData`` per thread), the
  whole physics loop in C without the GIL. ``mj_step`` evaluates the sensors
  (inside its ``mj_forward``) for the state it starts from, before integrating,
  so the ``sensordata`` that rollout stores after global step s belongs to the
  state after s steps: sample k is rollout step k n_sub. The record is rolled out
  for (n_t - 1) n_sub + 1 steps; the last one only produces sample n_t - 1.
* ``simulate_impulses_stepwise`` (the reference, in ``tests/oracles.py``): one input after another, a
  Python loop of ``mj_forward`` (read ``sensordata``), set ``ctrl``,
  ``mj_step(nstep=n_sub)`` per sample.

Why the bits agree: both compute every step as one ``mj_step`` from the same
state and control (the stepwise path's extra ``mj_forward`` per sample writes
only derived quantities, which ``mj_step`` recomputes from the state; the truss
has no constraints, so the solver warm start that rollout zeroes at each call
is never read), and the damping callback is the same C function, which keeps no
per-call state (``harness/sim/_damping.c``), so threads cannot change a result.
``tests/harness/sim/test_impulse.py`` checks the equality bitwise, over chunk boundaries
and for 1, 2 and 3 threads.

Scheduling, cancellation and progress. Rollout runs in C and cannot look at a
``CancelToken``, so the record is rolled out in chunks of ``chunk_samples``
samples; between rollout calls the token is checked and progress reported.
Each call advances the ``threads`` least advanced inputs by one chunk, so every
call has one rollout per thread: three tests on two threads take 1.5 chunk
times per chunk of record, not 2 (which one call of all three per chunk would
take). A chunk restarts from the full physics state (``mjSTATE_FULLPHYSICS``:
time, qpos, qvel, act) that the input's previous chunk ended with, which
continues the trajectory bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from harness.cancel import CancelToken
from harness.parallel import default_workers
from harness.sim.plant import Plant, modal_damping
from harness.sim.timing import steps_per_period

#: Pulse amplitude, N (unit-sample pulse: impulse of 1 N x dt).
PULSE_N = 1.0
#: Samples per input and rollout call, i.e. between cancellation checks and progress reports:
#: 1 s of a 1 kHz test, 10^4 RK4 steps of the damped truss per thread, ~0.3 s of CPU here
#: (~27 us per step), so a cancelled run stops within about a second even on a loaded
#: machine; a call costs ~1 ms besides the steps (thread hand-off, state and control arrays).
CANCEL_CHECK_SAMPLES = 1000
#: Physics steps per input and rollout call at most (a fine physics step makes a sample many steps):
#: ~0.3 s of CPU here, as ``CANCEL_CHECK_SAMPLES`` at the default step; it also bounds the rollout's
#: state and sensor arrays (n_inputs x steps x state size).
CANCEL_CHECK_STEPS = 10_000
#: The state a chunk hands to the next (everything ``mj_step`` reads that is not a user input).
FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


def default_threads(n_inputs: int) -> int:
    """Rollout threads by default: one per input, at most one per core this process may use.

    Parameters
    ----------
    n_inputs : number of impulse tests (one rollout each).
    """
    return max(1, min(n_inputs, default_workers()))


def simulate_impulses(plant: Plant, *, sample_rate_hz: float, duration_s: float, threads: int | None = None,
                      chunk_samples: int = CANCEL_CHECK_SAMPLES,
                      progress: Callable[[int], None] | None = None,
                      cancel: CancelToken | None = None) -> np.ndarray:
    """Noise-free impulse responses of every actuator to every sensor, all inputs at once in C.

    One ``mujoco.rollout`` rollout per input (the unit-sample pulse of the module
    docstring), on ``threads`` C threads with the native modal damping installed;
    the same bits as the stepwise reference (``tests/oracles.py``).

    Parameters
    ----------
    plant : the MuJoCo truss.
    sample_rate_hz : sensor sample rate, Hz; the physics step must divide its period.
    duration_s : record length, s; n_t = round(duration_s * sample_rate_hz) + 1 samples.
    threads : rollout threads, >= 1 (default ``default_threads``); the result does not depend on it.
    chunk_samples : samples per input and rollout call, >= 1 (cancellation and progress granularity).
    progress : called after each rollout call with the number of samples read so far, summed over
        the inputs (n_u n_t at the end).
    cancel : checked before each rollout call.

    Returns
    -------
    (n_t, n_y, n_u) array of Markov parameters, m/s per N of the pulse.

    Raises
    ------
    harness.cancel.Cancelled : ``cancel`` was requested (no partial result is returned).
    ValueError : the sample period is not a whole number of physics steps, or
        ``threads`` / ``chunk_samples`` < 1.
    RuntimeError : MuJoCo stopped a rollout after a simulation warning (an unstable integration).
    """
    m = plant.model
    n_sub, n_t = _sampling(plant, sample_rate_hz, duration_s)
    n_u = len(plant.actuator_ids)
    threads = default_threads(n_u) if threads is None else threads
    if threads < 1 or chunk_samples < 1:
        raise ValueError(f"threads = {threads}, chunk_samples = {chunk_samples}: both must be >= 1")
    n_steps = (n_t - 1) * n_sub + 1  # step k n_sub reads sample k; the last step only reads
    d0 = mujoco.MjData(m)
    state = np.empty((n_u, mujoco.mj_stateSize(m, FULL_STATE)))
    mujoco.mj_getState(m, d0, state[0], FULL_STATE)  # the model at rest at t = 0 (as mj_resetData)
    state[1:] = state[0]
    data = [d0] + [mujoco.MjData(m) for _ in range(threads - 1)]
    Y = np.empty((n_t, len(plant.sensor_adr), n_u))
    pos = np.zeros(n_u, dtype=int)  # physics steps done, per input
    # nthread = 0: no pool, the rollouts run on the calling thread (one MjData)
    with modal_damping(plant), mj_rollout.Rollout(nthread=threads if threads > 1 else 0) as pool:
        while (pos < n_steps).any():
            if cancel is not None:
                cancel.check()
            # the `threads` least advanced inputs, one chunk each: every call keeps every thread busy
            todo = [j for j in np.argsort(pos, kind="stable") if pos[j] < n_steps][:threads]
            n = min(chunk_samples * n_sub, CANCEL_CHECK_STEPS, *(n_steps - pos[j] for j in todo))
            ctrl = np.zeros((len(todo), n, m.nu))
            for r, j in enumerate(todo):  # global steps 0 .. n_sub - 1 carry the pulse
                ctrl[r, :max(0, n_sub - pos[j]), plant.actuator_ids[j]] = PULSE_N
            states, sensordata = pool.rollout(m, data, state[todo], ctrl)
            for r, j in enumerate(todo):
                _check_not_stopped(plant, j, states[r, -1, 0], pos[j], pos[j] + n)  # [0]: time
                first = -pos[j] % n_sub  # the first step of this call that starts at a sample time
                read = sensordata[r, first::n_sub][:, plant.sensor_adr]
                k0 = (pos[j] + first) // n_sub
                Y[k0:k0 + len(read), :, j] = read
                state[j] = states[r, -1]
                pos[j] += n
            if progress:
                progress(int(np.sum(-(-pos // n_sub))))  # samples read: ceil(steps / n_sub) per input
    return Y


def n_samples(*, sample_rate_hz: float, duration_s: float) -> int:
    """Samples in a record, n_t = round(duration_s * sample_rate_hz) + 1 (t = 0 and the end included).

    Parameters
    ----------
    sample_rate_hz : sensor sample rate, Hz.
    duration_s : record length, s.
    """
    return int(round(duration_s * sample_rate_hz)) + 1


def _check_not_stopped(plant: Plant, input_index: int, t_end_s: float, step0: int, step1: int) -> None:
    """Raise if rollout stopped stepping between global steps ``step0`` and ``step1``.

    After a MuJoCo warning (a non-finite or huge value: an unstable integration) ``mj_step``
    resets the state, and rollout then copies that state into the rest of its outputs instead of
    stepping on (the stepwise path would go on from the reset state). The state's time then
    lags the steps taken; half a step tells the two apart far above the rounding of t += h.
    """
    h = plant.timestep_s
    if not t_end_s > (step1 - 0.5) * h:
        raise RuntimeError(f"impulse test on input {plant.truss.actuator_names[input_index]}: MuJoCo stopped "
                           f"stepping between t = {step0 * h:.6g} s and {step1 * h:.6g} s after a simulation warning "
                           f"(unstable or non-finite state); check physics.timestep_s and the integrator")


def _sampling(plant: Plant, sample_rate_hz: float, duration_s: float) -> tuple[int, int]:
    """(n_sub, n_t): physics steps per sample period and samples in the record."""
    n_sub = steps_per_period("impulse.sample_rate_hz", 1.0 / sample_rate_hz, plant.timestep_s)
    return n_sub, n_samples(sample_rate_hz=sample_rate_hz, duration_s=duration_s)


def add_noise(Y_clean: np.ndarray, *, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Add white Gaussian noise of rms ``fraction`` x (rms of each noise-free channel).

    The paper's "normal distribution of 5 % rms noise" (Sec. V.A), read per channel:
    each of the n_y x n_u impulse responses gets its own level. All samples,
    including t = 0, are noisy, as a measurement would be.

    Parameters
    ----------
    Y_clean : (n_t, n_y, n_u) noise-free impulse responses, m/s.
    fraction : noise rms per channel as a fraction of its noise-free rms, >= 0.
    rng : the Generator that draws the noise.

    Returns
    -------
    Y_noisy : same shape as ``Y_clean``; noise_rms : (n_y, n_u) absolute noise rms.
    """
    if fraction < 0:
        raise ValueError(f"noise fraction = {fraction}: must be >= 0")
    rms = np.sqrt(np.mean(Y_clean**2, axis=0))
    noise_rms = fraction * rms
    return Y_clean + noise_rms * rng.standard_normal(Y_clean.shape), noise_rms
