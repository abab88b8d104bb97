"""Reduced-order models (ROMs) of an identified structure, and the seed's Tables 1-2.

ROM builders (all continuous, velocity outputs of every sensor, D = 0):

* ``moms_rom``: keep q_m and the residual coordinates with the largest effective
  interface mass (Sec. IV.B, Eqs. 21-25).
* ``modal_truncation`` / ``mt_msv_rom`` / ``mt_msm_rom``: keep the top-ranked normal
  modes of eta'' + Xi eta' + Omega eta = phi_u^T u, y = phi_s eta' (Sec. V.B).
* ``balanced_rom``: square-root balanced truncation of the full identified
  normal-mode model (python-control ``balred``, SLICOT AB09AD).

``build_rom`` dispatches on the configuration's method names (``ROM_METHODS``).

Rigid-body modes (free-free structures; omega < ``moms.mass_stiffness.RIGID_OMEGA_RAD_S``)
are kept by every ROM: the modal truncations keep them before ranking the elastic modes
(their measures are NaN, "not ranked"), MOMS keeps them in q_m (Eq. 15: q_m restrains every
rigid-body motion), and balanced truncation, which cannot balance poles at s = 0 (the
Gramians do not exist), keeps the rigid part (2 n_r states) and balances the elastic part
to N_C - 2 n_r states. Static completeness (Eq. 29) is then that of the *elastic* receptance
(``static_receptance``): the rigid-body part of H_d(s) is a double pole at 0 with no value
at s = 0.
Static completeness (Eq. 29) and the rows of Tables 1-2 are built from these; the
table *text* (Markdown, CSV) is in ``harness.report.tables``.

References
----------
The seed paper, Secs. IV-V.B, Eqs. (21)-(29), Tables 1 and 2; Moore, "Principal
component analysis in linear systems", IEEE TAC 26(1), 1981 (balanced truncation).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar, Sequence

import control
import numpy as np
import scipy.linalg

from moms import methods
from moms.mass_stiffness import RIGID_OMEGA_RAD_S, MomsModel, build_moms
from moms.methods import Method
from moms.ranking import Ranking, effective_interface_mass, mode_shape_magnitude, msv_ranking, rank_by
from moms.rigid import RIGID_MAX_HZ
from moms.types import NormalModes, SecondOrderModel, StateSpace

#: Method labels, as in the seed's Table 2 (``moms.methods.Method.label``).
METHOD_FULL = Method.FULL.label
METHOD_MOMS = Method.MOMS.label
METHOD_MT_MSV = Method.MT_MSV.label
METHOD_BR = Method.BR.label
METHOD_MT_MSM = Method.MT_MSM.label
#: ROM method names of the configuration (``harness.config.ControlConfig.methods``);
#: ``build_rom`` also accepts ``"full"`` (the full identified model).
ROM_METHODS = tuple(m.config_name for m in methods.ROM_METHODS)
#: Name of the full identified normal-mode model in ``build_rom``.
FULL_MODEL = Method.FULL.config_name
#: Result labels (``ReducedModel.method``, Table 2) of each ``build_rom`` name.
METHOD_LABELS = MappingProxyType({m.config_name: m.label for m in (*methods.ROM_METHODS, Method.FULL)})
#: Row order of the ROM methods in the seed's Table 2.
TABLE2_METHODS = tuple(m.config_name for m in (Method.MOMS, Method.MT_MSV, Method.BR, Method.MT_MSM))


@dataclass(frozen=True, eq=False)
class ReducedModel:
    """A reduced-order model and how it was chosen.

    Attributes
    ----------
    method : one of the ``METHOD_*`` labels.
    n_c : requested order N_C (first-order states). ``system.n_states == n_c`` except
        for ``moms_rom(..., n_z > 0)`` (Eq. 25), which has n_c + 2 n_z states of which
        n_c are estimated.
    system : continuous ``StateSpace``; inputs are the actuator forces (N), outputs the
        velocities of all sensors (m/s), D = 0.
    retained : (k,) int, retained candidates, ascending: residual-coordinate indices
        (MOMS), normal-mode indices (MT-*, full), balanced-state indices (BR).
    measure : (k,) the ranking measure of each retained candidate, normalized to a
        maximum of 1 over all candidates (BR: Hankel singular values, normalized).
    ranking : the full ``Ranking`` the selection came from.
    """

    method: str
    n_c: int
    system: StateSpace
    retained: np.ndarray
    measure: np.ndarray
    ranking: Ranking


@dataclass(frozen=True, eq=False)
class StaticCompleteness:
    """Zero-frequency receptance of a ROM against the truth (Eq. 29).

    Attributes
    ----------
    H_rom, H_true : (n_y, n_u) displacement receptances H_d(0), m/N.
    percent_norm_difference : 100 | ||H_rom|| - ||H_true|| | / ||H_true|| (spectral norm;
        the seed's "percentage difference in the norm").
    percent_error_norm : 100 ||H_rom - H_true|| / ||H_true|| (spectral norm).
    """

    H_rom: np.ndarray
    H_true: np.ndarray
    percent_norm_difference: float
    percent_error_norm: float


def _check_order(n_c: int, n_max: int, what: str, *, n_min: int = 2) -> None:
    if not isinstance(n_c, (int, np.integer)) or n_c % 2 or not n_min <= n_c <= n_max:
        raise ValueError(f"n_c = {n_c!r}: must be an even integer in [{n_min}, {n_max}] for {what}")


def normal_mode_state_space(modes: NormalModes, *, mode_indices: Sequence[int] | np.ndarray | None = None
                            ) -> StateSpace:
    """State space of (a subset of) the normal-mode model.

        eta'' + Xi eta' + Omega eta = phi_u^T u,   y = phi_s eta'
        x = [eta; eta'],  A = [[0, I], [-Omega, -Xi]],  B = [0; phi_u^T],  C = [0, phi_s]

    Parameters
    ----------
    modes : ``NormalModes`` (N modes).
    mode_indices : modes to keep (default all), in the state order wanted.

    Returns
    -------
    StateSpace with 2 len(mode_indices) states, D = 0.
    """
    idx = np.arange(modes.n_modes) if mode_indices is None else np.asarray(mode_indices, dtype=int)
    if idx.size and (idx.min() < 0 or idx.max() >= modes.n_modes):
        raise ValueError(f"mode_indices must be in [0, {modes.n_modes - 1}]; got {idx.tolist()}")
    k = idx.size
    lam = np.asarray(modes.omega_rad_s, dtype=float)[idx] ** 2
    xi = np.asarray(modes.Xi, dtype=float)[np.ix_(idx, idx)]
    a = np.block([[np.zeros((k, k)), np.eye(k)], [-np.diag(lam), -xi]])
    b = np.vstack([np.zeros((k, modes.phi_inputs.shape[0])), modes.phi_inputs[:, idx].T])
    c = np.hstack([np.zeros((modes.phi_sensors.shape[0], k)), modes.phi_sensors[:, idx]])
    return StateSpace(a=a, b=b, c=c, d=np.zeros((c.shape[0], b.shape[1])))


def full_order_model(modes: NormalModes) -> ReducedModel:
    """The full identified normal-mode model (all N modes, 2N states): the reference of Table 2.

    Parameters
    ----------
    modes : NormalModes
        Identified normal modes (N modes).

    Returns
    -------
    ReducedModel
        Method ``METHOD_FULL``, n_c = 2N; ``retained`` = arange(N), ``measure`` all 1.
    """
    n = modes.n_modes
    ranking = rank_by("all identified modes", np.ones(n))
    return ReducedModel(method=METHOD_FULL, n_c=2 * n, system=normal_mode_state_space(modes),
                        retained=np.arange(n), measure=np.ones(n), ranking=ranking)


def moms_rom(moms: MomsModel, n_c: int, *, n_z: int = 0) -> ReducedModel:
    """MOMS ROM: q_m plus the n_r residual coordinates of largest effective interface mass.

    n_r = N_C/2 - n_u (Eq. 24), or N_C/2 - n_u + n_z (Eq. 25) when n_z of the q_m are
    measured and not estimated (the returned model then has N_C + 2 n_z states). With
    retained partitions M_R, D_R, K_R of Mhat, Dhat, Khat and C_R of C_s,

        A_R = [[0, I], [-M_R^-1 K_R, -M_R^-1 D_R]],  B_R = [0; M_R^-1 [I; 0]],  C_R = [0, C_R]

    Parameters
    ----------
    moms : ``MomsModel`` (m = n_u retained DOF, N - m residual coordinates).
    n_c : ROM order N_C, even, in [2 n_u, 2 (N - n_z)].
    n_z : measured q_m DOF not estimated (Eq. 25), in [0, n_u]; 0 (Eq. 24) by default.

    Returns
    -------
    ReducedModel (method ``"MOMS"``); ``retained`` are residual-coordinate indices.
    """
    m, n_res = moms.n_retained, moms.n_residual
    if not isinstance(n_z, (int, np.integer)) or not 0 <= n_z <= m:
        raise ValueError(f"n_z = {n_z!r}: must be an integer in [0, {m}] (number of measured q_m DOF)")
    _check_order(n_c, 2 * (m + n_res - n_z), "a MOMS ROM", n_min=max(2, 2 * (m - n_z)))
    n_r = n_c // 2 - m + n_z  # Eq. (24) / (25)
    ranking = effective_interface_mass(moms.Mc)
    res = np.sort(ranking.top(n_r))
    idx = np.concatenate([np.arange(m), m + res])
    sel = np.ix_(idx, idx)
    sys = SecondOrderModel(M=moms.Mhat[sel], D=moms.Dhat[sel], K=moms.Khat[sel],
                           B=moms.B_hat[idx], C_vel=moms.C_s[:, idx]).state_space()
    return ReducedModel(method=METHOD_MOMS, n_c=int(n_c), system=sys, retained=res,
                        measure=ranking.normalized[res], ranking=ranking)


def rigid_mask(modes: NormalModes) -> np.ndarray:
    """(N,) bool, True for the rigid-body modes (omega < ``RIGID_OMEGA_RAD_S``, as Eq. 15).

    Parameters
    ----------
    modes : NormalModes
        Normal modes (N modes).
    """
    return np.asarray(modes.omega_rad_s, dtype=float) < RIGID_OMEGA_RAD_S


def rigid_first(name: str, measure: np.ndarray, rigid: np.ndarray) -> Ranking:
    """Ranking over all candidates with the rigid-body ones first (always kept), then the rest by measure.

    Parameters
    ----------
    name : str
        Label of the measure.
    measure : (n,) array
        The measure of each candidate; entries of rigid candidates are ignored (they
        may be NaN or inf, e.g. Eq. 28 at omega = 0), the others finite and >= 0.
    rigid : (n,) bool
        True for the rigid-body candidates.

    Returns
    -------
    Ranking
        ``measure`` and ``normalized`` are NaN ("not ranked") at the rigid candidates,
        ``normalized`` is relative to the largest elastic measure, and ``order`` lists the
        rigid candidates (ascending index) before the elastic ones (largest first). With no
        rigid candidate this is ``rank_by(name, measure)``.
    """
    rigid = np.asarray(rigid, dtype=bool)
    if not rigid.any():
        return rank_by(name, measure)
    measure = np.asarray(measure, dtype=float)
    flex = np.flatnonzero(~rigid)
    sub = rank_by(name, measure[flex])
    full = np.full(measure.shape, np.nan)
    norm = np.full(measure.shape, np.nan)
    full[flex], norm[flex] = sub.measure, sub.normalized
    order = np.concatenate([np.flatnonzero(rigid), flex[sub.order]])
    return Ranking(name=f"{name}; rigid-body modes first", measure=full, normalized=norm, order=order)


def modal_truncation(modes: NormalModes, n_c: int, *, ranking: Ranking, method: str) -> ReducedModel:
    """Modal truncation: keep the N_C/2 top-ranked normal modes.

    Parameters
    ----------
    modes : ``NormalModes`` (N modes).
    n_c : ROM order N_C, even, in [2, 2N]; at least 2 n_r with n_r rigid-body modes.
    ranking : ``Ranking`` over the N modes; with rigid-body modes it must rank them first
        (``rigid_first``), so that every ROM keeps them.
    method : label stored in the result.

    Returns
    -------
    ReducedModel; ``retained`` are mode indices, ascending (the state order).
    """
    if ranking.measure.shape != (modes.n_modes,):
        raise ValueError(f"ranking has {ranking.measure.size} candidates; must have N = {modes.n_modes}")
    rigid = rigid_mask(modes)
    n_r = int(rigid.sum())
    _check_order(n_c, 2 * modes.n_modes, "modal truncation", n_min=max(2, 2 * n_r))
    if n_r and not np.all(rigid[ranking.order[:n_r]]):
        raise ValueError(f"ranking {ranking.name!r} does not rank the {n_r} rigid-body modes first: a ROM must "
                         "keep them (use moms.reduction.rigid_first)")
    keep = np.sort(ranking.top(n_c // 2))
    return ReducedModel(method=method, n_c=int(n_c), system=normal_mode_state_space(modes, mode_indices=keep),
                        retained=keep, measure=ranking.normalized[keep], ranking=ranking)


def mt_msv_rom(modes: NormalModes, n_c: int, *, msv: np.ndarray) -> ReducedModel:
    """Modal truncation with modes ranked by modal singular value (MT-MSV, Sec. V.B).

    Parameters
    ----------
    modes : NormalModes
        Identified normal modes (N modes).
    n_c : int
        ROM order N_C, even, in [2, 2N].
    msv : (N,) array
        Modal singular values of the identified modes (from the ERA, Juang 1994
        eq. 5.50), any positive scale; entries of rigid-body modes are ignored (they are
        always kept; ``rigid_first``).

    Returns
    -------
    ReducedModel
        Method ``METHOD_MT_MSV``; ``retained`` are mode indices, ascending.
    """
    msv = np.asarray(msv, dtype=float)
    if msv.shape != (modes.n_modes,):
        raise ValueError(f"msv has shape {msv.shape}; must be ({modes.n_modes},), one per mode")
    rigid = rigid_mask(modes)
    ranking = rigid_first("modal singular value (MSV)", msv, rigid) if rigid.any() else msv_ranking(msv)
    return modal_truncation(modes, n_c, ranking=ranking, method=METHOD_MT_MSV)


def mt_msm_rom(modes: NormalModes, n_c: int, *, equation: int = 28) -> ReducedModel:
    """Modal truncation with modes ranked by mode shape magnitude (MT-MSM, Eqs. 26-28).

    Parameters
    ----------
    modes : NormalModes
        Identified normal modes (N modes); elastic omega > 0 for Eq. (28); rigid-body
        modes are always kept (``msm_ranking``).
    n_c : int
        ROM order N_C, even, in [2, 2N].
    equation : int
        27 (|phi_u|^2) or 28 (|phi_u|^2 / omega^2, the default).

    Returns
    -------
    ReducedModel
        Method ``METHOD_MT_MSM``; ``retained`` are mode indices, ascending.
    """
    return modal_truncation(modes, n_c, ranking=msm_ranking(modes, equation=equation), method=METHOD_MT_MSM)


def msm_ranking(modes: NormalModes, *, equation: int = 28) -> Ranking:
    """Mode-shape-magnitude ranking (Eqs. 27-28) with the rigid-body modes first (``rigid_first``).

    Parameters
    ----------
    modes : NormalModes
        Normal modes (N modes); the elastic ones have omega > 0 (Eq. 28 divides by omega^2).
    equation : int
        27 or 28.

    Returns
    -------
    Ranking
        Over the N modes.
    """
    rigid = rigid_mask(modes)
    if not rigid.any():
        return mode_shape_magnitude(modes.phi_inputs, modes.omega_rad_s, equation=equation)
    flex = np.flatnonzero(~rigid)
    sub = mode_shape_magnitude(modes.phi_inputs[:, flex], modes.omega_rad_s[flex], equation=equation)
    measure = np.full(modes.n_modes, np.nan)
    measure[flex] = sub.measure
    return rigid_first(sub.name, measure, rigid)


def balanced_rom(modes: NormalModes, n_c: int) -> ReducedModel:
    """Balanced truncation of the full identified normal-mode model to exactly N_C states.

    Uses ``control.balred(sys, n_c, method='truncate')`` (square-root balanced
    truncation, SLICOT AB09AD); the Hankel singular values come from
    ``control.hankel_singular_values``. The error bound is
    ||G - G_r||_inf <= 2 sum_{i > N_C} sigma_i.

    With n_r rigid-body modes (poles at s = 0, where the Gramians do not exist) the rigid
    part, 2 n_r normal-mode states, is kept exactly and only the elastic part is balanced,
    to N_C - 2 n_r states: G_r = G_rigid + (G_elastic)_balanced, and the bound holds for the
    elastic part.

    Parameters
    ----------
    modes : ``NormalModes``; the normal-mode model must be asymptotically stable.
    n_c : ROM order N_C, even, in [2, 2N] (with rigid-body modes [2 n_r + 2, 2N]) and at
        most the minimal order that SLICOT finds at its default tolerance.

    Returns
    -------
    ReducedModel (method ``"Balanced Reduction"``); ``retained`` = arange(N_C) and
    ``measure`` the normalized Hankel singular values of the kept balanced states
    (NaN for the kept rigid-body states, which come first).

    Raises
    ------
    ValueError : unstable model, or balred returned fewer than N_C states.
    """
    rigid = rigid_mask(modes)
    if rigid.any():
        return _balanced_with_rigid(modes, n_c, rigid)
    full = normal_mode_state_space(modes)
    _check_order(n_c, full.n_states, "balanced truncation")
    eig = np.linalg.eigvals(full.a)
    if np.any(eig.real >= 0):
        raise ValueError(f"balanced truncation needs a stable model; max Re(eig) = {eig.real.max():.3g} >= 0 "
                         "(remove or flip unstable identified modes first)")
    sys = control.ss(full.a, full.b, full.c, full.d)
    hsv = np.asarray(control.hankel_singular_values(sys), dtype=float)
    with warnings.catch_warnings(record=True) as caught:
        # SLICOT warns when N_C exceeds the minimal order; that case becomes the ValueError below.
        warnings.simplefilter("always")
        red = control.balred(sys, n_c, method="truncate")
    if red.nstates != n_c:
        notes = " ".join(" ".join(str(w.message).split()) for w in caught)
        raise ValueError(f"n_c = {n_c}: balanced truncation returned {red.nstates} states (the model's minimal "
                         f"order at SLICOT's tolerance); choose n_c in [2, {red.nstates}]. SLICOT: {notes}")
    for w in caught:  # anything else SLICOT said is passed on
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    ranking = rank_by("Hankel singular value", hsv)
    kept = np.arange(n_c)
    system = StateSpace(a=np.asarray(red.A), b=np.asarray(red.B), c=np.asarray(red.C), d=np.asarray(red.D))
    return ReducedModel(method=METHOD_BR, n_c=int(n_c), system=system, retained=kept,
                        measure=ranking.normalized[kept], ranking=ranking)


def _balanced_with_rigid(modes: NormalModes, n_c: int, rigid: np.ndarray) -> ReducedModel:
    """Rigid part kept (2 n_r states), elastic part balanced to N_C - 2 n_r states; block diagonal."""
    n_r = int(rigid.sum())
    _check_order(n_c, 2 * modes.n_modes, "balanced truncation with rigid-body modes", n_min=2 * n_r + 2)
    rig = normal_mode_state_space(modes, mode_indices=np.flatnonzero(rigid))
    flex = np.flatnonzero(~rigid)
    elastic = NormalModes(omega_rad_s=modes.omega_rad_s[flex], zeta=modes.zeta[flex],
                          phi_sensors=modes.phi_sensors[:, flex], phi_inputs=modes.phi_inputs[:, flex],
                          Xi=np.asarray(modes.Xi)[np.ix_(flex, flex)], collocated=modes.collocated,
                          complexity=modes.complexity[flex])
    bal = balanced_rom(elastic, n_c - 2 * n_r)
    a = scipy.linalg.block_diag(rig.a, bal.system.a)
    system = StateSpace(a=a, b=np.vstack([rig.b, bal.system.b]), c=np.hstack([rig.c, bal.system.c]),
                        d=np.zeros((rig.c.shape[0], rig.b.shape[1])))
    hsv = np.concatenate([np.full(2 * n_r, np.nan), bal.ranking.measure])
    norm = np.concatenate([np.full(2 * n_r, np.nan), bal.ranking.normalized])
    ranking = Ranking(name=f"{bal.ranking.name}; rigid-body states first", measure=hsv, normalized=norm,
                      order=np.concatenate([np.arange(2 * n_r), 2 * n_r + bal.ranking.order]))
    kept = np.arange(n_c)
    return ReducedModel(method=METHOD_BR, n_c=int(n_c), system=system, retained=kept, measure=norm[kept],
                        ranking=ranking)


def build_rom(method: str, n_c: int, *, modes: NormalModes, msv: np.ndarray, moms: MomsModel,
              msm_equation: int) -> ReducedModel:
    """The ROM of one configured method at order N_C.

    ========== ==========================================================
    ``method`` ROM
    ========== ==========================================================
    "MOMS"     ``moms_rom(moms, n_c)`` (Eqs. 21-24)
    "MT-MSV"   ``mt_msv_rom(modes, n_c, msv=msv)``
    "MT-MSM"   ``mt_msm_rom(modes, n_c, equation=msm_equation)`` (Eq. 27 or 28)
    "BR"       ``balanced_rom(modes, n_c)``
    "full"     ``full_order_model(modes)``: all N modes, 2N states; ``n_c`` is ignored
    ========== ==========================================================

    Parameters
    ----------
    method : str
        One of ``ROM_METHODS`` or ``"full"``.
    n_c : int
        ROM order N_C (first-order states), even; see each builder for its range.
        Ignored for ``"full"``.
    modes : NormalModes
        Identified normal modes (N modes).
    msv : (N,) array
        Modal singular values of ``modes`` (from the ERA), used by ``"MT-MSV"``.
    moms : MomsModel
        MOMS model of ``modes`` (``build_moms(modes)``), used by ``"MOMS"``.
    msm_equation : int
        27 or 28, the mode-shape-magnitude measure of ``"MT-MSM"``.

    Returns
    -------
    ReducedModel
        ``method`` is the label ``METHOD_LABELS[method]``.

    Raises
    ------
    ValueError
        If ``method`` is not a valid name, or from the builder (order out of range).
    """
    m = Method.from_config(method)
    if m is Method.MOMS:
        return moms_rom(moms, n_c)
    if m is Method.MT_MSV:
        return mt_msv_rom(modes, n_c, msv=msv)
    if m is Method.MT_MSM:
        return mt_msm_rom(modes, n_c, equation=msm_equation)
    if m is Method.BR:
        return balanced_rom(modes, n_c)
    return full_order_model(modes)


def static_receptance(sys: StateSpace) -> np.ndarray:
    """Zero-frequency displacement receptance of a velocity-output model (Eq. 29).

    Eq. (29) is H_d(0) = -C_d A^-1 B for displacement outputs; with velocity outputs
    y = C_v x the displacement is y/s, i.e. C_d = C_v A^-1, so H_d(0) = -C_v A^-2 B.

    With rigid-body modes (eigenvalues of A with |lambda| < 2 pi ``RIGID_MAX_HZ``) H_d(s) has
    a double pole at s = 0 and no static value; what is returned is the receptance of the
    *elastic* part, -C_e A_e^-2 B_e, where (A_e, B_e, C_e) is the spectral complement of the
    zero-eigenvalue subspace (ordered real Schur form, block-decoupled by a Sylvester
    equation). For a normal-mode model this is sum over elastic modes of
    phi_y phi_u^T / omega^2 (the elastic, "free-free" flexibility: the receptance with the
    rigid-body inertia part phi_r phi_r^T / s^2 removed); it is independent of the state
    coordinates, so ROMs, the identified model and the truth are compared alike.

    Parameters
    ----------
    sys : continuous ``StateSpace``.

    Returns
    -------
    (n_y, n_u) array, m/N.
    """
    if sys.dt_s is not None:
        raise ValueError(f"static_receptance needs a continuous model; got dt_s = {sys.dt_s}")
    sys = elastic_part(sys)
    x = np.linalg.solve(sys.a, sys.b)
    return -sys.c @ np.linalg.solve(sys.a, x)  # Eq. (29) with C_d = C_v A^-1


def elastic_part(sys: StateSpace, *, max_hz: float = RIGID_MAX_HZ) -> StateSpace:
    """The model without its eigenvalues below ``max_hz`` (rigid-body part), input-output decoupled.

    A = Z T Z^T (real Schur, the k eigenvalues with |lambda| < 2 pi max_hz first),
    T = [[T11, T12], [0, T22]]; with T11 X - X T22 = -T12 the elastic subsystem is
    (T22, Z2^T B, C (Z2 + Z1 X)), and G(s) = G_rigid(s) + G_elastic(s) exactly.

    Parameters
    ----------
    sys : continuous ``StateSpace``.
    max_hz : bound of the rigid-body band, Hz (default ``moms.rigid.RIGID_MAX_HZ``).

    Returns
    -------
    StateSpace
        ``sys`` itself if no eigenvalue is in the band, else the elastic subsystem
        (n - k states, same inputs, outputs and D).
    """
    bound = 2 * np.pi * max_hz
    lam = np.linalg.eigvals(sys.a)
    if not np.any(np.abs(lam) < bound):
        return sys
    t, z, k = scipy.linalg.schur(sys.a, output="real", sort=lambda re, im: bool(np.hypot(re, im) < bound))
    t11, t12, t22 = t[:k, :k], t[:k, k:], t[k:, k:]
    x = scipy.linalg.solve_sylvester(t11, -t22, -t12)
    return StateSpace(a=t22, b=z[:, k:].T @ sys.b, c=sys.c @ (z[:, k:] + z[:, :k] @ x), d=sys.d, dt_s=sys.dt_s)


def static_completeness(rom: StateSpace, truth: StateSpace) -> StaticCompleteness:
    """Error in static completeness of a ROM against the truth (Table 2, Eq. 29).

    With rigid-body modes, of the elastic receptances (``static_receptance``).

    Parameters
    ----------
    rom, truth : continuous velocity-output models with the same inputs and outputs.

    Returns
    -------
    StaticCompleteness (spectral norms, percent).
    """
    if (rom.n_outputs, rom.n_inputs) != (truth.n_outputs, truth.n_inputs):
        raise ValueError(f"rom is {rom.n_outputs}x{rom.n_inputs} but truth is {truth.n_outputs}x{truth.n_inputs} "
                         "(outputs x inputs); they must match")
    h_r, h_t = static_receptance(rom), static_receptance(truth)
    n_t = np.linalg.norm(h_t, 2)
    if not n_t > 0:
        raise ValueError("truth static receptance is zero; the static completeness error is undefined")
    return StaticCompleteness(
        H_rom=h_r, H_true=h_t,
        percent_norm_difference=float(100.0 * abs(np.linalg.norm(h_r, 2) - n_t) / n_t),
        percent_error_norm=float(100.0 * np.linalg.norm(h_r - h_t, 2) / n_t),
    )


@dataclass(frozen=True, eq=False)
class Table1Row:
    """One row of Table 1 (ordered, max-normalized modal controllability measures).

    Mode numbers are 1-based: residual coordinates by ascending residual frequency,
    normal modes by ascending frequency. MOMS cells are ``None`` (N/A) for the rows of
    the retained physical DOF.
    """

    rom_dof: int
    moms_residual_mode: int | None
    moms_measure: float | None
    msv_mode: int
    msv_measure: float
    msm_mode: int
    msm_measure: float

    COLUMNS: ClassVar[tuple[tuple[str, str], ...]] = (
        ("rom_dof", "Second-order ROM DOF"),
        ("moms_residual_mode", "MOMS residual mode"), ("moms_measure", "MOMS normalized measure"),
        ("msv_mode", "MT-MSV normal mode"), ("msv_measure", "MT-MSV normalized measure"),
        ("msm_mode", "MT-MSM normal mode"), ("msm_measure", "MT-MSM normalized measure"),
    )


@dataclass(frozen=True, eq=False)
class Table2Row:
    """One row of Table 2 (error in ROM static completeness, percent)."""

    model: str
    n_c: int
    percent_norm_difference: float
    percent_error_norm: float

    COLUMNS: ClassVar[tuple[tuple[str, str], ...]] = (
        ("model", "Model"), ("n_c", "N_c"),
        ("percent_norm_difference", "Percent error (norm difference)"),
        ("percent_error_norm", "Percent error (error norm)"),
    )


def table1_rows(moms: MomsModel, modes: NormalModes, *, msv: np.ndarray, n_c: int,
                msm_equation: int = 28) -> tuple[Table1Row, ...]:
    """Table 1: ordered normalized measures for MOMS, MT-MSV and MT-MSM up to N_C.

    Row k (1..N_C/2) is the k-th second-order ROM DOF: for MOMS rows 1..n_u are the
    physical DOF (N/A) and row n_u + j the j-th ranked residual coordinate by
    effective interface mass (Eq. 23); for MT-MSV / MT-MSM the k-th ranked mode.

    Parameters
    ----------
    moms : MomsModel
        MOMS model of ``modes`` (``build_moms(modes)``), n_u retained DOF.
    modes : NormalModes
        Identified normal modes (N modes).
    msv : (N,) array
        Modal singular values of the modes.
    n_c : int
        Largest ROM order N_C (first-order states), even, in [2 n_u, 2 N]; the table has
        N_C / 2 rows (the seed's Table 1: N_C = 30).
    msm_equation : int
        27 or 28, the MT-MSM measure.

    Returns
    -------
    tuple of Table1Row
        N_C / 2 rows, ROM DOF 1 .. N_C / 2.
    """
    m = moms.n_retained
    _check_order(n_c, 2 * modes.n_modes, "Table 1", n_min=2 * m)
    k = n_c // 2
    eim = effective_interface_mass(moms.Mc)
    msv = np.asarray(msv, dtype=float)
    rigid = rigid_mask(modes)
    msv_r = rigid_first("modal singular value (MSV)", msv, rigid) if rigid.any() else msv_ranking(msv)
    msm_r = msm_ranking(modes, equation=msm_equation)
    if msv_r.measure.shape != (modes.n_modes,):
        raise ValueError(f"msv has shape {msv_r.measure.shape}; must be ({modes.n_modes},)")
    rows = []
    for r in range(k):
        res = int(eim.order[r - m]) if r >= m else None
        rows.append(Table1Row(
            rom_dof=r + 1,
            moms_residual_mode=None if res is None else res + 1,
            moms_measure=None if res is None else float(eim.normalized[res]),
            msv_mode=int(msv_r.order[r]) + 1, msv_measure=float(msv_r.normalized[msv_r.order[r]]),
            msm_mode=int(msm_r.order[r]) + 1, msm_measure=float(msm_r.normalized[msm_r.order[r]]),
        ))
    return tuple(rows)


def table2_rows(modes: NormalModes, truth: StateSpace, *, msv: np.ndarray, orders: Sequence[int],
                moms: MomsModel | None = None, msm_equation: int = 28) -> tuple[Table2Row, ...]:
    """Table 2: static completeness error (Eq. 29) of the full identified model and of each ROM.

    Rows: full order (2N), then for each method of ``TABLE2_METHODS`` (MOMS, MT-MSV,
    balanced, MT-MSM, the seed's order) one row per order in ``orders``.

    Parameters
    ----------
    modes : NormalModes
        Identified normal modes (N modes).
    truth : StateSpace
        Continuous full-order truth with velocity outputs (e.g.
        ``SecondOrderModel(...).state_space()``), the same inputs and outputs as ``modes``.
    msv : (N,) array
        Modal singular values of the modes.
    orders : sequence of int
        ROM orders N_C (first-order states), each even (the seed's Table 2: 24, 12).
    moms : MomsModel or None
        MOMS model of ``modes``; built here with ``build_moms(modes)`` if ``None``.
    msm_equation : int
        27 or 28, the MT-MSM measure.

    Returns
    -------
    tuple of Table2Row
        1 + 4 len(orders) rows, percentages of Eq. (29).
    """
    moms = build_moms(modes) if moms is None else moms
    full = full_order_model(modes)
    by_method: dict[str, list[Table2Row]] = {}
    for n_c in orders:
        for method in TABLE2_METHODS:
            rom = build_rom(method, n_c, modes=modes, msv=msv, moms=moms, msm_equation=msm_equation)
            e = static_completeness(rom.system, truth)
            by_method.setdefault(rom.method, []).append(
                Table2Row(rom.method, rom.n_c, e.percent_norm_difference, e.percent_error_norm))
    e = static_completeness(full.system, truth)
    rows = [Table2Row(full.method, full.n_c, e.percent_norm_difference, e.percent_error_norm)]
    for method_rows in by_method.values():
        rows.extend(method_rows)
    return tuple(rows)
