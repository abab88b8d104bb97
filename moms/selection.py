"""Which identified modes are physical: a criterion from the test data alone (no truth model).

ERA fits every pole the Hankel matrix needs to reproduce the data at the chosen order,
and over-specifying the order (the standard practice, Juang 1994 Sec. 5.6; Pappa et al.
1993) also returns *computational* modes that fit noise. They are told apart from the
structure's modes by indicators ERA and CBSI compute anyway. A mode is kept if it passes
every test; a dropped mode carries the reasons of all the tests it failed:

* **coherent or strong**: EMAC (extended modal amplitude coherence, Pappa et al. 1993: the
  mode's identified dynamics predict its observability / controllability rows T steps
  later) >= ``EMAC_COHERENT``, or MSV (modal singular value, Juang 1994 eq. 5.50,
  normalized to the strongest mode) >= ``MSV_WEAK``. Noise modes have EMAC ~ 0 *and* an MSV
  at the noise floor; a true mode near the top of the spectrum may have a low EMAC (its
  response has decayed into the noise within T steps) but stands above the floor;
* **real**: MPC (modal phase collinearity of the sensor shape) >= ``MPC_MIN`` and CBSI
  complexity of the residue <= ``COMPLEXITY_MAX`` (a proportionally damped structure has
  real, rank-one residues);
* **damping range**: 0 < zeta < ``ZETA_MAX``;
* **rigid-body band**: poles below ``moms.rigid.RIGID_MAX_HZ`` are not elastic modes:
  rigid-body modes of a free-free structure (taken from the discrete model by
  ``moms.rigid``) or, for a fixed structure, noise;
* **persistence** (stabilization across the order sweep) is computed and reported, and is a
  test only if ``SelectionCriteria.persistence_min`` > 0 (default 0: see ``PERSISTENCE_MIN``; the
  harness sets it from the config key ``identification.persistence_min``).

Then CBSI drops the modes it cannot mass-normalize (``moms.cbsi.normalize_modes``).
The thresholds come from ``benchmarks/study_identification.py`` (noise 1-20 %, 5 seeds,
five truss layouts, 100 data sets: no spurious mode kept; its tables are in the README).

References
----------
R. S. Pappa, K. B. Elliott and A. Schenk, "Consistent-mode indicator for the
eigensystem realization algorithm", J. Guidance 16(5):852-858, 1993 (EMAC, MPC, CMI).
J.-N. Juang, *Applied System Identification*, Prentice Hall, 1994, ch. 5.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from moms.era import ModeTable, Realization
from moms.rigid import RIGID_MAX_HZ

#: Persistence match: relative frequency tolerance, 1 % (the classical stabilization-diagram
#: criterion, ``moms.era.STAB_FREQ_RTOL``).
PERSIST_FREQ_RTOL = 0.01
#: Persistence match: MAC of the sensor shapes at least this (classical 0.98, ``moms.era.STAB_MAC_MIN``;
#: lowered to 0.9 because the weakest true modes at 20 % noise move by MAC 0.9-0.98 between orders).
PERSIST_MAC_MIN = 0.9
#: Persistence counts the orders of the sweep within this many states of the judged order (a
#: weakly excited true mode first appears near the order that has room for it: over the whole
#: 40..80 sweep of the default truss the top modes are found in only 1/3 of the orders).
PERSIST_WINDOW = 10
#: Smallest persistence of a kept mode: 0, i.e. persistence is reported but is not a test. All
#: orders of the sweep come from one Hankel factorization, so a noise mode persists as well as
#: a physical one: in the study spurious modes were found in up to 100 % of the nearby orders,
#: while true modes near the top of the spectrum, which first appear at the chosen order, were
#: found in 0 % (the reference run's 252 Hz mode). A user may raise it (``SelectionCriteria``).
PERSISTENCE_MIN = 0.0
#: A mode with EMAC below this is *incoherent* (its identified dynamics do not predict its own
#: response T steps later, Pappa et al. 1993); an incoherent mode is kept only if it is not weak.
#: Study: 99 % of the spurious modes had EMAC < 0.11 (max 0.137; the ones at >= 0.1 all had
#: complexity >= 0.30); 0.1 rather than 0.2 keeps the reference run's 252 Hz mode (EMAC 0.116).
EMAC_COHERENT = 0.1
#: A mode with MSV (normalized to the strongest mode) below this is *weak*. Study (README): with
#: EMAC_COHERENT = 0.2 this is the smallest MSV that kept no spurious mode over 74 data sets and
#: 5 diagnosed cases (spurious modes: MSV <= 0.083; at 0.075 a 315 Hz spurious mode of a 12-bay
#: truss at 20 % noise, MSV 0.069, was close); true modes with EMAC < 0.2 had MSV 0.05-0.2.
MSV_WEAK = 0.08
#: Smallest MPC of a physical mode (real, proportionally damped modes give 1; study: spurious
#: modes down to 0.05, true modes >= 0.5 at 20 % noise, >= 0.7 at <= 10 %).
MPC_MIN = 0.6
#: Largest CBSI complexity ||Im G|| / ||G|| of a physical mode (proportional damping gives 0;
#: study: 95 % of the true modes <= 0.17 (the rest mostly in clusters of nearly coincident modes,
#: which ERA mixes), spurious modes >= 0.08, median 0.40; the coherent-looking spurious modes
#: (EMAC >= 0.1) all >= 0.30, hence 0.27).
COMPLEXITY_MAX = 0.27
#: Damping ratio of a physical mode is in (0, ZETA_MAX): a lightly damped structure (the
#: truss: 0.1 %) has no mode near critical damping; noise poles reached zeta = 0.29.
ZETA_MAX = 0.2
#: Reason given to a pole below ``RIGID_MAX_HZ`` when rigid-body modes are expected.
RIGID_REASON = "rigid-body (handled by moms.rigid)"


@dataclass(frozen=True, eq=False)
class SelectionCriteria:
    """Thresholds of the physical-mode criterion (defaults: the module constants).

    Attributes
    ----------
    persistence_min : smallest fraction of the other sweep orders (within ``PERSIST_WINDOW``)
        in which the mode is found (0: not a test).
    freq_rtol : persistence match, relative frequency tolerance.
    mac_min : persistence match, smallest MAC of the sensor shapes.
    emac_coherent : EMAC below which a mode is incoherent.
    msv_weak : MSV below which a mode is weak; an incoherent weak mode is dropped.
    mpc_min : smallest MPC.
    complexity_max : largest CBSI complexity.
    zeta_max : largest damping ratio (the smallest is 0, exclusive).
    rigid_max_hz : poles below this frequency, Hz, are not elastic modes.
    """

    persistence_min: float = PERSISTENCE_MIN
    freq_rtol: float = PERSIST_FREQ_RTOL
    mac_min: float = PERSIST_MAC_MIN
    emac_coherent: float = EMAC_COHERENT
    msv_weak: float = MSV_WEAK
    mpc_min: float = MPC_MIN
    complexity_max: float = COMPLEXITY_MAX
    zeta_max: float = ZETA_MAX
    rigid_max_hz: float = RIGID_MAX_HZ


@dataclass(frozen=True, eq=False)
class ModeSelection:
    """The physical-mode decision for each mode of one ERA ``ModeTable`` (its order of modes).

    Attributes
    ----------
    kept : (N,) bool, the mode passed every test.
    reasons : (N,) why each mode was dropped ("; "-joined when several), "" for a kept mode.
    persistence : (N,) fraction of the other sweep orders in which the mode was found.
    emac, mpc, msv, zeta : (N,) the ERA indicators the decision saw (MSV only reported).
    complexity : (N,) CBSI complexity of each mode's residue.
    freq_hz : (N,) natural frequency, Hz.
    criteria : the thresholds applied.
    """

    kept: np.ndarray
    reasons: tuple[str, ...]
    persistence: np.ndarray
    emac: np.ndarray
    mpc: np.ndarray
    msv: np.ndarray
    zeta: np.ndarray
    complexity: np.ndarray
    freq_hz: np.ndarray
    criteria: SelectionCriteria

    @property
    def n_modes(self) -> int:
        """Number of modes N judged (kept and dropped)."""
        return self.kept.shape[0]

    @property
    def kept_index(self) -> np.ndarray:
        """(n_kept,) int indices of the kept modes, ascending (= ascending frequency)."""
        return np.flatnonzero(self.kept)

    @property
    def dropped_index(self) -> np.ndarray:
        """(n_dropped,) int indices of the dropped modes, ascending."""
        return np.flatnonzero(~self.kept)

    def drop(self, index, reason: str) -> ModeSelection:
        """A copy with the modes ``index`` also dropped, ``reason`` appended to theirs.

        Parameters
        ----------
        index : sequence of int, 0-based mode indices (into this selection's modes).
        reason : why (e.g. CBSI could not mass-normalize them).

        Returns
        -------
        ``ModeSelection``.
        """
        idx = np.asarray(index, dtype=int).reshape(-1)
        kept = self.kept.copy()
        kept[idx] = False
        reasons = list(self.reasons)
        for i in idx:
            reasons[i] = f"{reasons[i]}; {reason}" if reasons[i] else reason
        return dataclasses.replace(self, kept=kept, reasons=tuple(reasons))


def persistence(realization: Realization, sweep, *, freq_rtol: float = PERSIST_FREQ_RTOL,
                mac_min: float = PERSIST_MAC_MIN, window: int = PERSIST_WINDOW) -> np.ndarray:
    """Fraction of the nearby orders of a sweep in which each mode of ``realization`` is found.

    Mode i (frequency f_i, sensor shape c_i) is found at another order if that order's
    mode j of nearest frequency has |f_j - f_i| < ``freq_rtol`` f_i and
    MAC(c_i, c_j) = |c_i^H c_j|^2 / (|c_i|^2 |c_j|^2) > ``mac_min`` (the frequency and
    shape tests of a stabilization diagram, ``moms.era.stabilization_diagram``; damping
    is left out: at zeta = 0.1 % its 5 % tolerance is 5e-5, below the damping scatter of
    well identified modes).

    Parameters
    ----------
    realization : the realization whose modes are judged.
    sweep : sequence of ``Realization`` of the order sweep; the ones of another order within
        ``window`` states of ``realization.order`` count (at least one).
    freq_rtol, mac_min : match tolerances.
    window : largest |order difference|, states.

    Returns
    -------
    (N,) array in [0, 1].
    """
    others = [r for r in sweep if r.order != realization.order and abs(r.order - realization.order) <= window]
    if not others:
        raise ValueError(f"persistence needs at least one order other than {realization.order} within {window} "
                         f"states of it in the sweep; got orders {[r.order for r in sweep]}")
    m = realization.modes
    count = np.zeros(m.n_modes)
    if m.n_modes == 0:
        return count
    for r in others:
        o = r.modes
        if o.n_modes == 0:
            continue
        j = np.argmin(np.abs(m.freq_hz[:, None] - o.freq_hz[None, :]), axis=1)
        near = np.abs(o.freq_hz[j] - m.freq_hz) < freq_rtol * m.freq_hz
        c1, c2 = m.c_modal, o.c_modal[:, j]
        mac = np.abs(np.sum(c1.conj() * c2, axis=0)) ** 2 / (
            np.sum(np.abs(c1) ** 2, axis=0) * np.sum(np.abs(c2) ** 2, axis=0))
        count += near & (mac > mac_min)
    return count / len(others)


def select_modes(modes: ModeTable, *, persistence: np.ndarray, complexity: np.ndarray,
                 rigid_body_expected: bool = False,
                 criteria: SelectionCriteria = SelectionCriteria()) -> ModeSelection:
    """Decide which identified modes are physical, with every reason for each dropped one.

    Parameters
    ----------
    modes : ERA modes of one order (``Realization.modes``), N modes.
    persistence : (N,) from ``persistence``.
    complexity : (N,) CBSI complexity of each mode (``moms.cbsi.complexity``).
    rigid_body_expected : the structure is free-free: a pole below ``criteria.rigid_max_hz``
        is labelled ``RIGID_REASON`` (``moms.rigid`` takes it) instead of noise.
    criteria : thresholds.

    Returns
    -------
    ``ModeSelection``.
    """
    n = modes.n_modes
    pers = np.asarray(persistence, dtype=float)
    cx = np.asarray(complexity, dtype=float)
    if pers.shape != (n,) or cx.shape != (n,):
        raise ValueError(f"persistence {pers.shape} and complexity {cx.shape} must be ({n},), one per mode")
    c = criteria
    tests = (
        (modes.freq_hz < c.rigid_max_hz,
         lambda i: RIGID_REASON if rigid_body_expected else
         f"below {c.rigid_max_hz:g} Hz with no rigid-body mode expected (noise): f = {modes.freq_hz[i]:.3g} Hz"),
        ((modes.zeta <= 0) | (modes.zeta >= c.zeta_max),
         lambda i: f"damping out of range: zeta = {modes.zeta[i]:.3g} not in (0, {c.zeta_max:g})"),
        (~(pers >= c.persistence_min),
         lambda i: f"not persistent: found in {100 * pers[i]:.0f} % of the other orders < {100 * c.persistence_min:.0f} %"),
        (~((modes.emac >= c.emac_coherent) | (modes.msv >= c.msv_weak)),
         lambda i: f"incoherent and weak: EMAC {modes.emac[i]:.3f} < {c.emac_coherent:g} and MSV "
                   f"{modes.msv[i]:.3f} < {c.msv_weak:g}"),
        (~(modes.mpc >= c.mpc_min),
         lambda i: f"MPC {modes.mpc[i]:.3f} < {c.mpc_min:g}"),
        (~(cx <= c.complexity_max),
         lambda i: f"complexity {cx[i]:.3f} > {c.complexity_max:g}"),
    )
    reasons = [[] for _ in range(n)]
    for fail, why in tests:
        for i in np.flatnonzero(fail):
            reasons[i].append(why(i))
    kept = np.array([not r for r in reasons], dtype=bool)
    return ModeSelection(kept=kept, reasons=tuple("; ".join(r) for r in reasons), persistence=pers,
                         emac=modes.emac.copy(), mpc=modes.mpc.copy(), msv=modes.msv.copy(),
                         zeta=modes.zeta.copy(), complexity=cx.copy(), freq_hz=modes.freq_hz.copy(),
                         criteria=criteria)
