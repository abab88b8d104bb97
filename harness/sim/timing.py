"""Periods in physics steps: a sample or controller period must be a whole number of MuJoCo steps.

The control period must be an integer multiple of the physics step (dm_control's rule): the
impulse tests read the sensors every n_sub steps and the closed loop holds each force for
n_sub steps. Pure Python, so that ``harness.config`` checks it without importing MuJoCo.
"""

from __future__ import annotations

#: A period is a whole number of physics steps to this relative tolerance (``steps_per_period``).
STEP_RATIO_RTOL = 1e-9


def steps_per_period(key: str, period_s: float, timestep_s: float) -> int:
    """Physics steps per period (a sample or controller period), which must be a whole number.

    Parameters
    ----------
    key : what the period comes from, for the message (e.g. ``"closed_loop.controller_rate_hz"``).
    period_s : the period, s, > 0.
    timestep_s : the physics step h, s, > 0.

    Returns
    -------
    n = period_s / timestep_s, an integer >= 1.

    Raises
    ------
    ValueError : the ratio is below 1 or not an integer to ``STEP_RATIO_RTOL`` relative.
    """
    n = round(period_s / timestep_s)
    if n < 1 or abs(n * timestep_s - period_s) > STEP_RATIO_RTOL * period_s:
        raise ValueError(f"{key}: the physics step {timestep_s:g} s must divide the period {period_s:g} s "
                         f"an integer number of times (ratio is {period_s / timestep_s:.6g})")
    return n
