"""``moms.selection``: the physical-mode criterion (no truth model).

Oracles: hand-built mode tables whose indicators sit on either side of each threshold
(each test fails alone, with its reason); persistence of the exact truss modes over an
order sweep of noise-free ERA (every mode found at every order: 1.0) and of a mode that
moves by more than the tolerance between orders (0).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import hand_state_space
from harness.sim.impulse import add_noise
from harness.sim.truss import normal_modes
from moms import selection
from moms.era import ModeTable, era_orders
from moms.discretize import discretize_zoh, markov_parameters
from moms.selection import RIGID_REASON, SelectionCriteria, persistence, select_modes
from moms.types import StateSpace

pytestmark = pytest.mark.numerics

DT_S = 1e-3


def table(freq_hz, *, zeta=1e-3, emac=0.9, mpc=0.99, msv=None, c_modal=None) -> ModeTable:
    f = np.asarray(freq_hz, dtype=float)
    n = f.size
    w = 2 * np.pi * f
    z = np.broadcast_to(np.asarray(zeta, dtype=float), (n,)).copy()
    lam = -z * w + 1j * w * np.sqrt(1 - z**2)
    c = np.ones((3, n), complex) if c_modal is None else c_modal
    return ModeTable(lambda_c=lam, z=np.exp(lam * DT_S), omega_rad_s=w, freq_hz=f, zeta=z,
                     b_modal=np.ones((n, 2), complex), c_modal=c,
                     msv=np.linspace(1, 0.1, n) if msv is None else np.broadcast_to(np.asarray(msv, float), (n,)).copy(),
                     emac=np.broadcast_to(np.asarray(emac, float), (n,)).copy(),
                     mpc=np.broadcast_to(np.asarray(mpc, float), (n,)).copy())


def test_each_test_drops_with_its_reason():
    c = SelectionCriteria()
    f = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 0.5 * c.rigid_max_hz]
    zeta = [1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1.5 * c.zeta_max, -1e-4, 1e-3]
    emac = [0.9, 0.5 * c.emac_coherent, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9]
    mpc = [0.99, 0.99, 0.5 * c.mpc_min, 0.99, 0.99, 0.99, 0.99, 0.99]
    cx = np.array([0.01, 0.01, 0.01, 1.5 * c.complexity_max, 0.01, 0.01, 0.01, 0.01])
    msv = [1.0, 0.5 * c.msv_weak, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    pers = np.array([1.0, 1.0, 1.0, 1.0, 0.2, 1.0, 1.0, 1.0])
    sel = select_modes(table(f, zeta=zeta, emac=emac, mpc=mpc, msv=msv), persistence=pers, complexity=cx,
                       criteria=dataclasses.replace(c, persistence_min=0.5))
    assert sel.kept.tolist() == [True] + [False] * 7
    assert sel.reasons[0] == ""
    for i, pattern in [(1, "incoherent and weak"), (2, "MPC"), (3, "complexity"), (4, "not persistent"), (5, "damping out of range"),
                       (6, "damping out of range"), (7, "no rigid-body mode expected")]:
        assert pattern in sel.reasons[i], (i, sel.reasons[i])
        assert ";" not in sel.reasons[i]  # one failed test each
    assert sel.kept_index.tolist() == [0] and sel.dropped_index.tolist() == list(range(1, 8))


def test_thresholds_are_inclusive_at_the_boundary():
    c = SelectionCriteria()
    sel = select_modes(table([10.0, 20.0], emac=[c.emac_coherent, 0.0], mpc=c.mpc_min, msv=[0.0, c.msv_weak]),
                       persistence=np.zeros(2), complexity=np.full(2, c.complexity_max))
    assert sel.kept.tolist() == [True, True]  # coherent but weak; incoherent but strong


def test_default_persistence_is_reported_not_tested():
    sel = select_modes(table([10.0]), persistence=np.zeros(1), complexity=np.zeros(1))
    assert sel.kept.tolist() == [True] and sel.persistence.tolist() == [0.0]


def test_several_failures_are_all_reported_and_rigid_body_label():
    c = SelectionCriteria()
    sel = select_modes(table([20.0, 0.01], emac=0.0, mpc=0.1, msv=0.0), persistence=np.zeros(2),
                       complexity=np.ones(2), rigid_body_expected=True,
                       criteria=dataclasses.replace(c, persistence_min=0.5))
    assert sel.reasons[0].count(";") == 3  # persistence, incoherent and weak, MPC, complexity
    assert sel.reasons[1].startswith(RIGID_REASON)
    assert not sel.kept.any()
    assert c.rigid_max_hz == selection.RIGID_MAX_HZ


def test_nan_indicators_fail_their_tests():
    sel = select_modes(table([10.0], emac=np.nan, mpc=np.nan, msv=np.nan), persistence=np.ones(1),
                       complexity=np.full(1, np.nan))
    assert not sel.kept[0] and sel.reasons[0].count(";") == 2


def test_drop_appends_a_reason():
    sel = select_modes(table([10.0, 20.0]), persistence=np.ones(2), complexity=np.zeros(2))
    out = sel.drop([1], "CBSI: not normalizable")
    assert out.kept.tolist() == [True, False] and out.reasons[1] == "CBSI: not normalizable"
    assert sel.kept.all()  # frozen: the original is unchanged
    again = out.drop([1], "second")
    assert again.reasons[1] == "CBSI: not normalizable; second"


def test_wrong_lengths_raise():
    with pytest.raises(ValueError, match=r"must be \(2,\), one per mode"):
        select_modes(table([10.0, 20.0]), persistence=np.ones(3), complexity=np.zeros(2))


@pytest.fixture(scope="module")
def clean_sweep(truss):
    """ERA at orders 72, 74, 76 of nearly noise-free data (1e-6 rms noise: H(0) has full rank)."""
    a, b, c = hand_state_space(truss)
    ss = StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1])))
    y, _ = add_noise(markov_parameters(discretize_zoh(ss, DT_S), 2001), fraction=1e-6, rng=np.random.default_rng(5))
    return era_orders(y, DT_S, orders=[72, 74, 76], n_block_rows=100, n_block_cols=600)


def test_persistence_of_exact_modes_is_one(clean_sweep, truss):
    f_true = normal_modes(truss.M, truss.K)[0] / (2 * np.pi)
    for r in clean_sweep:
        true = np.abs(r.modes.freq_hz[:, None] / f_true[None, :] - 1).min(axis=1) < 1e-6
        assert true.sum() == 36
        np.testing.assert_array_equal(persistence(r, clean_sweep)[true], 1.0)


def test_a_moving_or_reshaped_mode_is_not_persistent(clean_sweep):
    r0 = clean_sweep[0]                   # order 72: the 36 truss modes
    m = r0.modes
    assert m.n_modes == 36
    moved = dataclasses.replace(m, freq_hz=m.freq_hz * np.where(np.arange(36) == 5, 1.02, 1.0))
    c = m.c_modal.copy()
    c[:, 9] = np.roll(c[:, 9], 1) * np.array([1, -1, 1, -1, 1, -1])  # another shape, same frequency
    reshaped = dataclasses.replace(m, c_modal=c)
    other = dataclasses.replace(r0, order=74)
    p_moved = persistence(r0, [r0, dataclasses.replace(other, modes=moved)])
    p_shape = persistence(r0, [r0, dataclasses.replace(other, modes=reshaped)])
    assert p_moved[5] == 0.0 and np.delete(p_moved, 5).min() == 1.0
    assert p_shape[9] == 0.0 and np.delete(p_shape, 9).min() == 1.0
    # orders farther than the window do not count; none left is an error
    with pytest.raises(ValueError, match=r"at least one order other than 72 within 2 states"):
        persistence(r0, clean_sweep[:1] + clean_sweep[2:], window=2)


@pytest.mark.mujoco  # harness.stages.identify imports the MuJoCo plant module; no simulation runs
def test_identification_persistence_min_reaches_the_criterion(clean_sweep, truss):
    """``identification.persistence_min`` > 0 makes persistence a test in the identify stage's selection."""
    from harness.config import config_from_dict
    from harness.stages.identify import select_and_normalize  # lazy: pulls in MuJoCo

    r0 = clean_sweep[0]
    moved = dataclasses.replace(r0.modes, freq_hz=r0.modes.freq_hz * np.where(np.arange(36) == 5, 1.02, 1.0))
    sweep = [r0, dataclasses.replace(r0, order=74, modes=moved)]  # mode 5 is found at no other order
    coll = np.array(truss.collocated_rows)
    default, _ = select_and_normalize(r0, sweep, coll, rigid_body_expected=False)
    assert default.kept.all()  # the default: reported, not a test
    cfg = config_from_dict({"identification": {"persistence_min": 0.5}})
    criteria = SelectionCriteria(persistence_min=cfg.identification.persistence_min)
    sel, modes = select_and_normalize(r0, sweep, coll, rigid_body_expected=False, criteria=criteria)
    assert sel.dropped_index.tolist() == [5] and "not persistent" in sel.reasons[5] and modes.n_modes == 35


class _Stop(Exception):
    pass


@pytest.mark.mujoco  # harness.stages.identify imports the MuJoCo plant module; no simulation runs
def test_identify_stage_selects_with_the_configured_persistence_min(truss, monkeypatch):
    """``identify`` hands ``identification.persistence_min`` to every selection of its order study."""
    from types import SimpleNamespace

    from harness.config import config_from_dict
    from harness.stages import identify as stage  # lazy: pulls in MuJoCo

    a, b, c = hand_state_space(truss)
    ss = StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1])))
    y = markov_parameters(discretize_zoh(ss, DT_S), 2001)
    seen = []

    def spy(*args, criteria, **kwargs):
        seen.append(criteria)
        raise _Stop

    monkeypatch.setattr(stage, "select_and_normalize", spy)
    idc = config_from_dict({"identification": {"order": 72, "order_sweep_min": 72, "order_sweep_max": 76,
                                               "hankel_block_rows": 100, "hankel_block_cols": 600,
                                               "persistence_min": 0.25}}).identification
    plant = SimpleNamespace(truss=SimpleNamespace(collocated_rows=truss.collocated_rows, sensor_dof=truss.sensor_dof,
                                                  spec=SimpleNamespace(fixed_nodes=("b0", "t0"))))
    with pytest.raises(_Stop):
        stage.identify(SimpleNamespace(Y_noisy=y, dt_s=DT_S), plant, idc)
    assert [c.persistence_min for c in seen] == [0.25]
