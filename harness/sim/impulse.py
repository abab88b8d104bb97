"""Impulse tests on the MuJoCo truss -> Markov parameters, plus seeded measurement noise.

Convention (the same as ``moms.sampling``): on input j a *unit-sample pulse*,
u_j = 1 N held over the first sample period [0, dt) and 0 after (ZOH), all
other inputs 0, the structure at rest at t = 0. Every sensor is read at
t_k = k dt, k = 0 .. n_t - 1, after ``mj_forward`` so that ``sensordata``
belongs to the current state (after ``mj_step`` it lags one physics step).
Then Y[k, :, j] is exactly the k-th Markov parameter of the ZOH discretization:
Y_0 = D = 0 (velocity outputs), Y_k = C A_d^(k-1) B_d.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from harness.cancel import CancelToken
from harness.config import integer_ratio
from harness.sim.plant import Plant, modal_damping

#: Pulse amplitude, N (unit-sample pulse: impulse of 1 N x dt).
PULSE_N = 1.0
#: Samples between cancellation checks: 1 s of a 1 kHz test, ~0.5 s of wall time
#: (measured 0.48 ms per sample of 10 physics steps), so a cancelled test stops
#: within a second; the check itself costs ~0.1 us.
CANCEL_CHECK_SAMPLES = 1000


def simulate_impulses(plant: Plant, *, sample_rate_hz: float, duration_s: float,
                      progress: Callable[[str], None] | None = None,
                      cancel: CancelToken | None = None) -> np.ndarray:
    """Noise-free impulse responses of every actuator to every sensor.

    Parameters
    ----------
    plant : the MuJoCo truss.
    sample_rate_hz : sensor sample rate; the physics step must divide its period.
    duration_s : record length; n_t = round(duration_s * sample_rate_hz) + 1 samples.
    progress : called with a one-line message per input.
    cancel : checked before each input and every ``CANCEL_CHECK_SAMPLES`` samples.

    Returns
    -------
    (n_t, n_y, n_u) array of Markov parameters, m/s.

    Raises
    ------
    harness.cancel.Cancelled : ``cancel`` was requested (no partial result is returned).
    """
    m = plant.model
    dt = 1.0 / sample_rate_hz
    n_sub = integer_ratio("impulse.sample_rate_hz", dt, plant.timestep_s)
    n_t = int(round(duration_s * sample_rate_hz)) + 1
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
