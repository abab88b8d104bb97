"""A fine physics step does not make the simulation loops deaf to a cancellation (issue 19, item 3).

At the finest step ``harness.limits`` allows for the test truss (omega_max h >= 1e-3, here
1800 steps per 1 ms controller tick), one recorded block of the closed loop is 9 x 10^5
physics steps (~25 s); the loop then also checks its token every ``CANCEL_CHECK_STEPS`` steps
inside the block, and the impulse rollout bounds its chunk in steps the same way.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from harness.cancel import Cancelled, CancelToken
from harness.sim import closed_loop
from harness.sim.impulse import simulate_impulses
from harness.sim.plant import load_plant
from harness.sim.truss import to_mjcf
from conftest import ZETA

pytestmark = pytest.mark.mujoco

PERIOD_S = 1e-3
#: Physics steps per tick: the finest step the config allows for the default truss (h = 5.6e-7 s).
N_SUB = 1800
#: A cancellation must stop the loop within this, s: the issue's test bound (2 s; a check every ~0.3 s of CPU, slower on a loaded machine).
WITHIN_S = 2.0


@pytest.fixture(scope="module")
def fine_plant(truss):
    return load_plant(to_mjcf(truss), truss, zeta=ZETA, timestep_s=PERIOD_S / N_SUB)


def cancel_after(token: CancelToken, delay_s: float) -> list[float]:
    t = []
    def fire():
        t.append(time.monotonic())
        token.cancel()
    threading.Timer(delay_s, fire).start()
    return t


def test_closed_loop_checks_inside_a_long_block(fine_plant):
    n_u, n_z = len(fine_plant.actuator_ids), 3
    ctrl = closed_loop.DiscreteController(a=np.zeros((1, 1)), b=np.zeros((1, n_z)), c=np.zeros((n_u, 1)),
                                          d=np.zeros((n_u, n_z)), dt_s=PERIOD_S, feedback_rows=np.arange(n_z))
    noise = closed_loop.NoiseSource(W=np.eye(n_u), V=1e-2 * np.eye(n_z), dt_s=PERIOD_S,
                                    rng=np.random.default_rng(1))
    token = CancelToken()
    blocks = []
    fired = cancel_after(token, 0.3)
    with pytest.raises(Cancelled):
        closed_loop.simulate(fine_plant, ctrl, noise, n_ticks=5000, on_block=blocks.append, cancel=token)
    assert time.monotonic() - fired[0] < WITHIN_S
    assert blocks == []  # the first 500-tick block never completed: nothing half is handed over


def test_impulse_rollout_chunks_are_bounded_in_steps(fine_plant):
    token = CancelToken()
    fired = cancel_after(token, 0.3)
    with pytest.raises(Cancelled):
        simulate_impulses(fine_plant, sample_rate_hz=1 / PERIOD_S, duration_s=2.0, threads=1, cancel=token)
    assert time.monotonic() - fired[0] < WITHIN_S
