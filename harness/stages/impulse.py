"""Stage 2, impulse: MuJoCo impulse tests -> Markov parameters, with seeded measurement noise."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.config import ImpulseConfig
from harness.progress import Reporter
from harness.sim.impulse import add_noise, default_threads, n_samples, simulate_impulses
from harness.stages.plant import PlantResult
from moms.discretize import discretize_zoh, markov_parameters


@dataclass(frozen=True, eq=False)
class ImpulseSummary:
    """Key figures of the impulse test (the manifest's ``summary.impulse``).

    Attributes
    ----------
    n_t : samples per channel.
    dt_s : sample period, s.
    mujoco_vs_exact_zoh_max_rel_rms_err, mujoco_vs_exact_zoh_median_rel_rms_err : largest and median
        ``ImpulseResult.rel_rms_err`` over the channels.
    """

    n_t: int
    dt_s: float
    mujoco_vs_exact_zoh_max_rel_rms_err: float
    mujoco_vs_exact_zoh_median_rel_rms_err: float


@dataclass(frozen=True, eq=False)
class ImpulseResult:
    """Impulse-test data (the unit-sample ZOH pulse convention of ``harness.sim.impulse``).

    Attributes
    ----------
    dt_s : sample period, s.
    Y_clean : (n_t, n_y, n_u) noise-free MuJoCo Markov parameters, m/s per N of the pulse.
    Y_noisy : (n_t, n_y, n_u) the same with measurement noise: the test data.
    Y_exact_zoh : (n_t, n_y, n_u) Markov parameters of the exact ZOH discretization of the truth.
    seed : the run's seed (the noise came from its ``impulse-noise`` stream).
    noise_rms_fraction : noise rms as a fraction of each channel's noise-free rms.
    noise_rms : (n_y, n_u) absolute noise rms per channel, m/s.
    sensor_names, actuator_names : channel names.
    """

    dt_s: float
    Y_clean: np.ndarray
    Y_noisy: np.ndarray
    Y_exact_zoh: np.ndarray
    seed: int
    noise_rms_fraction: float
    noise_rms: np.ndarray
    sensor_names: tuple[str, ...]
    actuator_names: tuple[str, ...]

    @property
    def t_s(self) -> np.ndarray:
        """(n_t,) sample times, s."""
        return np.arange(self.Y_clean.shape[0]) * self.dt_s

    @property
    def rel_rms_err(self) -> np.ndarray:
        """(n_y, n_u) rms of MuJoCo minus exact ZOH over the exact response's rms, per channel."""
        e = self.Y_exact_zoh
        return np.sqrt(np.mean((self.Y_clean - e) ** 2, axis=0)) / np.sqrt(np.mean(e**2, axis=0))

    def summary(self) -> ImpulseSummary:
        """Key figures (manifest)."""
        err = self.rel_rms_err
        return ImpulseSummary(n_t=self.Y_clean.shape[0], dt_s=self.dt_s,
                              mujoco_vs_exact_zoh_max_rel_rms_err=float(err.max()),
                              mujoco_vs_exact_zoh_median_rel_rms_err=float(np.median(err)))


def impulse(plant: PlantResult, cfg: ImpulseConfig, *, rng: np.random.Generator, seed: int,
            threads: int | None = None, cancel: CancelToken | None = None,
            progress: Reporter | None = None) -> ImpulseResult:
    """One impulse test per actuator on the MuJoCo truss, plus noise from ``rng``.

    Parameters
    ----------
    plant : the plant stage's result.
    cfg : sample rate (Hz), record length (s) and noise level (fraction of channel rms).
    rng : Generator of the measurement noise.
    seed : the run's seed, recorded with the data.
    threads : rollout threads (default ``harness.sim.impulse.default_threads``: one per input, at most
        one per core); the data do not depend on it.
    cancel : checked between rollout calls (chunks of ``harness.sim.impulse.CANCEL_CHECK_SAMPLES`` samples).
    progress : counts the samples read, over all inputs: a bar, or lines with an ETA.

    Returns
    -------
    ``ImpulseResult``.
    """
    dt = 1.0 / cfg.sample_rate_hz
    n_u = len(plant.mujoco_plant.actuator_ids)
    threads = default_threads(n_u) if threads is None else threads
    n_t = n_samples(sample_rate_hz=cfg.sample_rate_hz, duration_s=cfg.duration_s)
    desc = f"impulse tests ({n_u} inputs on {threads} thread{'s' if threads > 1 else ''})"
    counter = progress.counter(desc, n_u * n_t, unit="samples") if progress else contextlib.nullcontext(None)
    with counter as count:
        Y = simulate_impulses(plant.mujoco_plant, sample_rate_hz=cfg.sample_rate_hz, duration_s=cfg.duration_s,
                              threads=threads, progress=count, cancel=cancel)
    truth_ss = plant.truth.second_order.state_space()
    exact = markov_parameters(discretize_zoh(truth_ss, dt), Y.shape[0])
    Yn, noise_rms = add_noise(Y, fraction=cfg.noise_rms_fraction, rng=rng)
    return ImpulseResult(dt_s=dt, Y_clean=Y, Y_noisy=Yn, Y_exact_zoh=exact, seed=seed,
                         noise_rms_fraction=cfg.noise_rms_fraction, noise_rms=noise_rms,
                         sensor_names=tuple(plant.truss.sensor_names),
                         actuator_names=tuple(plant.truss.actuator_names))
