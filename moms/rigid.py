"""Rigid-body modes of a free-free structure from an ERA realization of velocity pulse responses.

For a force input and a velocity output a rigid-body mode (eta'' = phi_u^T u,
y = phi_y eta') is one state, eta', with A_c = 0: its transfer function is
phi_y phi_u^T / s, a pole at s = 0 with residue phi_y phi_u^T. In the ZOH pulse
convention of ``moms.discretize`` its discrete pole is z = 1 and its pulse response is
the constant phi_y phi_u^T dt per unit-sample force (the displacement eta is not seen
by a velocity sensor, so ERA's minimal realization has no state for it).

With n_r rigid-body modes ERA returns a near-degenerate cluster of n_r poles near
z = 1 (real, or pairs at ~0 Hz, possibly |z| slightly > 1 from noise); the poles and
eigenvectors inside the cluster are not individually determined, but the cluster's
summed residue is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from moms.types import NormalModes, StateSpace

#: Poles below this natural frequency, Hz, are treated as rigid-body modes (here) and
#: not as elastic modes (``moms.selection``). A pole that completes less than one cycle
#: over the longest window ERA can use (the whole record: 10 s at the default
#: ``impulse.duration_s``, frequency resolution 1 / 10 s = 0.1 Hz; the default Hankel
#: window spans 4.4 s, 0.23 Hz) cannot be told from a rigid-body pole. The lowest
#: elastic mode of any configured truss is far above (cantilever 2.48 Hz, free-free
#: 13.0 Hz for the default 9-bay geometry).
RIGID_MAX_HZ = 0.1
#: A cluster pole's summed residue is split into ``n_rigid`` shapes by the eigenvalues of its
#: collocated block; the next eigenvalue, relative to the n_rigid-th, must be below this for
#: the data to agree with n_rigid rigid-body modes (noise-free: ~1e-12; see ``rigid_modes``).
MAX_RESIDUE_RANK_RATIO = 0.05
#: Terms of the series log(I + E) E^-1 = sum_j (-1)^j E^j / (j + 1) stop when the next term
#: is below this relative to the first (double-precision round-off).
SERIES_RTOL = 1e-17
#: Upper bound on the number of series terms (||E|| <= 2 pi RIGID_MAX_HZ dt << 1 converges in a few).
SERIES_MAX_TERMS = 60
#: Rigid-body motions of a planar body, in the column order of ``planar_rigid_shapes``.
RIGID_MOTION_NAMES = ("x translation", "z translation", "rotation in the x-z plane")
#: A singular value of the rigid input matrix below this fraction of sqrt(n_nodes) (the norm of
#: a unit translation over all nodes) means an input combination cannot reach that motion.
REACH_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class RigidCluster:
    """The poles of an ERA realization near z = 1, taken jointly, and their summed residue.

    Attributes
    ----------
    z : (k,) complex discrete poles of the cluster (|ln z| / (2 pi dt) < ``max_hz``).
    lambda_c : (k,) complex continuous poles ln(z) / dt, rad/s.
    freq_hz : (k,) |lambda_c| / (2 pi), Hz.
    residue : (n_y, n_u) summed continuous residue of the cluster, C_r B_c,r (for velocity
        outputs per force: sum of phi_y phi_u^T over the rigid modes, 1/kg).
    a_c : (k, k) continuous cluster matrix logm(A_r) / dt, 1/s (near 0).
    """

    z: np.ndarray
    lambda_c: np.ndarray
    freq_hz: np.ndarray
    residue: np.ndarray
    a_c: np.ndarray

    @property
    def n_poles(self) -> int:
        """Number of poles k in the cluster."""
        return self.z.shape[0]


@dataclass(frozen=True, eq=False)
class RigidModes:
    """Mass-normalized rigid-body modes from a cluster residue.

    Attributes
    ----------
    modes : ``NormalModes`` of the n_r rigid-body modes: omega = 0, zeta = 0, Xi = 0,
        ``phi_inputs`` (n_u, n_r) and ``phi_sensors`` (n_y, n_r) in 1/sqrt(kg) with
        phi_y phi_u^T = the rank-n_r part of the cluster residue. Any rotation
        phi Q (Q orthogonal n_r x n_r) is an equally valid mass-normalized basis of the
        rigid subspace; this one is the eigenbasis of the collocated block.
    cluster : the pole cluster they come from.
    collocated_eigenvalues : (n_pairs,) eigenvalues of the symmetric collocated block of
        the residue, descending, 1/kg.
    rank_ratio : collocated_eigenvalues[n_r] / collocated_eigenvalues[n_r - 1] (0 if there are
        only n_r pairs): how far the data are from n_r rigid-body modes.
    asymmetry : ||B - B^T||_F / ||B||_F of the collocated block B (0 for exact data).
    truncation_error : ||R - phi_y phi_u^T||_F / ||R||_F of the whole residue R.
    """

    modes: NormalModes
    cluster: RigidCluster
    collocated_eigenvalues: np.ndarray
    rank_ratio: float
    asymmetry: float
    truncation_error: float


def _log_ratio(e: np.ndarray) -> np.ndarray:
    """log(I + E) E^-1 by its power series (analytic at E = 0, where logm and the inverse are not)."""
    out = np.eye(e.shape[0])
    term = np.eye(e.shape[0])
    for j in range(1, SERIES_MAX_TERMS):
        term = -term @ e
        step = term / (j + 1)
        out = out + step
        if np.linalg.norm(step) <= SERIES_RTOL:
            return out
    raise ValueError(f"the rigid-body cluster's A_r - I has norm {np.linalg.norm(e):.3g}: the series for "
                     f"log(A_r) (A_r - I)^-1 did not converge in {SERIES_MAX_TERMS} terms")


def rigid_cluster(discrete: StateSpace, *, max_hz: float = RIGID_MAX_HZ) -> RigidCluster:
    """The poles near z = 1 of a discrete realization, block-decoupled, with their summed residue.

    The real Schur form A = Z T Z^T is ordered with the cluster first (``scipy.linalg.schur``,
    sort by |ln z| / (2 pi dt) < ``max_hz``), and T = [[T11, T12], [0, T22]] is block-
    diagonalized by the Sylvester solution X of T11 X - X T22 = -T12, so that the cluster
    subsystem is (A_r, B_r, C_r) = (T11, Z1^T B - X Z2^T B, C Z1). Its continuous form
    (ZOH convention of ``moms.discretize``, as ``moms.era``) is A_c,r = logm(A_r) / dt and
    B_c,r = (A_r - I)^-1 A_c,r B_r, computed as log(I + E) E^-1 B_r / dt with E = A_r - I
    (a power series: the cluster poles are within 2 pi ``max_hz`` dt of 1), and the
    summed residue sum_i Res_{s = lambda_i} C (sI - A_c)^-1 B_c = C_r B_c,r does not depend
    on the basis within the cluster: it is well determined even where the individual
    poles and eigenvectors of a near-degenerate cluster are not.

    Parameters
    ----------
    discrete : ``Realization.discrete`` of ``moms.era``: (n, n) A_d, (n, n_u) B_d per N per
        sample, (n_y, n) C, ``dt_s`` set.
    max_hz : cluster bound, Hz, > 0 (default ``RIGID_MAX_HZ``).

    Returns
    -------
    ``RigidCluster`` (possibly with k = 0 poles and a zero residue).
    """
    if discrete.dt_s is None:
        raise ValueError("rigid_cluster needs a discrete realization (dt_s set), e.g. Realization.discrete")
    if not max_hz > 0:
        raise ValueError(f"max_hz = {max_hz!r}: must be > 0")
    dt = float(discrete.dt_s)
    bound = 2 * np.pi * max_hz * dt

    def near_one(re, im=0.0):
        with np.errstate(divide="ignore"):
            return bool(abs(np.log(complex(re, im))) < bound)

    t, z_s, k = scipy.linalg.schur(discrete.a, output="real", sort=near_one)
    n_y, n_u = discrete.n_outputs, discrete.n_inputs
    if k == 0:
        empty = np.zeros(0, dtype=complex)
        return RigidCluster(z=empty, lambda_c=empty, freq_hz=np.zeros(0), residue=np.zeros((n_y, n_u)),
                            a_c=np.zeros((0, 0)))
    t11, t12, t22 = t[:k, :k], t[:k, k:], t[k:, k:]
    x = scipy.linalg.solve_sylvester(t11, -t22, -t12) if t22.size else np.zeros((k, 0))
    b_r = z_s[:, :k].T @ discrete.b - x @ (z_s[:, k:].T @ discrete.b)
    c_r = discrete.c @ z_s[:, :k]
    e = t11 - np.eye(k)
    a_c = (_log_ratio(e) @ e) / dt                                    # logm(A_r) / dt
    b_c = _log_ratio(e) @ b_r / dt                                    # (A_r - I)^-1 A_c,r B_r
    z = np.linalg.eigvals(t11)
    lam = np.log(z.astype(complex)) / dt
    order = np.argsort(np.abs(lam), kind="stable")
    return RigidCluster(z=z[order], lambda_c=lam[order], freq_hz=np.abs(lam[order]) / (2 * np.pi),
                        residue=c_r @ b_c, a_c=a_c)


def rigid_modes(cluster: RigidCluster, *, collocated, n_rigid: int) -> RigidModes:
    """Mass-normalize n_r rigid-body modes through the driving points (CBSI-like, seed Step 2).

    The summed residue R = Phi_r,y Phi_r,u^T (n_y x n_u, velocity per force, 1/kg) has the
    collocated block B = R[collocated rows, their inputs] = Phi_r,u Phi_r,u^T: symmetric
    positive semidefinite of rank n_r, whatever basis of the rigid subspace is used. With
    the n_r leading eigenpairs (mu, V) of (B + B^T) / 2,

        Phi_r,u = V diag(sqrt(mu)),    Phi_r,y = R[:, inputs] V diag(1 / sqrt(mu))

    (least squares over the collocated columns; inputs without a collocated sensor get
    their rows of Phi_r,u by least squares over all sensors). Phi_r^T M Phi_r = I holds in
    the sense of the elastic modes' CBSI normalization (seed Eq. 4): the residue of each
    mass-normalized mode is phi_y phi_u^T. Any Phi_r Q with Q orthogonal is an equally
    valid mass-normalized basis (rigid-body modes are degenerate at omega = 0); this
    function returns the eigenbasis of the collocated block.

    The number of rigid-body modes is physics (3 for a free planar body) and is given;
    the data must agree: the cluster needs >= n_r poles, the n_r-th eigenvalue of the
    collocated block must be positive, and the next one must be below
    ``MAX_RESIDUE_RANK_RATIO`` times it. Otherwise a ``ValueError`` says which check failed.

    Parameters
    ----------
    cluster : from ``rigid_cluster``.
    collocated : (n_u,) ints, the sensor row of each input's collocated sensor, or -1
        (``moms.cbsi.NO_COLLOCATED_SENSOR``); at least n_r pairs.
    n_rigid : number of rigid-body modes n_r >= 1.

    Returns
    -------
    ``RigidModes``; its ``modes`` have omega = 0 exactly (the identified cluster
    frequencies, below the record's resolution, are in ``cluster.freq_hz``).
    """
    coll = np.asarray(collocated, dtype=int)
    r = cluster.residue
    n_y, n_u = r.shape
    if coll.shape != (n_u,):
        raise ValueError(f"collocated has shape {coll.shape}; must be ({n_u},), one sensor row per input")
    if not isinstance(n_rigid, (int, np.integer)) or n_rigid < 1:
        raise ValueError(f"n_rigid = {n_rigid!r}: must be an integer >= 1")
    j_in = np.flatnonzero(coll >= 0)
    j_out = coll[j_in]
    if j_in.size < n_rigid:
        raise ValueError(f"{j_in.size} collocated pairs cannot mass-normalize {n_rigid} rigid-body modes "
                         f"(need >= {n_rigid} driving points)")
    if cluster.n_poles < n_rigid:
        raise ValueError(f"ERA found {cluster.n_poles} poles below {RIGID_MAX_HZ} Hz but the structure has "
                         f"{n_rigid} rigid-body modes: a rigid-body motion is not in the identified model "
                         f"(raise identification.order, or check that the inputs reach every rigid-body motion)")
    blk = r[np.ix_(j_out, j_in)]
    asym = float(np.linalg.norm(blk - blk.T) / np.linalg.norm(blk)) if np.any(blk) else 0.0
    mu, vec = np.linalg.eigh(0.5 * (blk + blk.T))
    mu, vec = mu[::-1], vec[:, ::-1]
    if not mu[n_rigid - 1] > 0:
        raise ValueError(f"the rigid-body cluster's collocated residue has eigenvalues {mu.round(6).tolist()} 1/kg: "
                         f"fewer than {n_rigid} positive ones, so not every rigid-body mode is seen at the "
                         f"driving points")
    ratio = float(max(mu[n_rigid], 0.0) / mu[n_rigid - 1]) if mu.size > n_rigid else 0.0
    if ratio > MAX_RESIDUE_RANK_RATIO:
        raise ValueError(f"the rigid-body cluster's collocated residue has rank > {n_rigid}: eigenvalue "
                         f"{n_rigid + 1} is {ratio:.3g} of eigenvalue {n_rigid} (allowed <= "
                         f"{MAX_RESIDUE_RANK_RATIO}); the data do not agree with {n_rigid} rigid-body modes "
                         f"(a slow elastic mode below {RIGID_MAX_HZ} Hz, or a mechanism?)")
    sq = np.sqrt(mu[:n_rigid])
    phi_u = np.zeros((n_u, n_rigid))
    phi_u[j_in] = vec[:, :n_rigid] * sq                                # B = Phi_u Phi_u^T (Eq. 4 normalization)
    phi_y = r[:, j_in] @ vec[:, :n_rigid] / sq                          # R[:, j_in] = Phi_y Phi_u[j_in]^T
    rest = np.flatnonzero(coll < 0)
    if rest.size:
        phi_u[rest] = np.linalg.lstsq(phi_y, r[:, rest], rcond=None)[0].T
    trunc = float(np.linalg.norm(r - phi_y @ phi_u.T) / np.linalg.norm(r))
    zeros = np.zeros(n_rigid)
    modes = NormalModes(omega_rad_s=zeros.copy(), zeta=zeros.copy(), phi_sensors=phi_y, phi_inputs=phi_u,
                        Xi=np.zeros((n_rigid, n_rigid)), collocated=coll.copy(),
                        complexity=np.full(n_rigid, trunc))
    return RigidModes(modes=modes, cluster=cluster, collocated_eigenvalues=mu, rank_ratio=ratio,
                      asymmetry=asym, truncation_error=trunc)


def merge_modes(rigid: NormalModes, elastic: NormalModes) -> NormalModes:
    """Rigid-body modes first, then the elastic ones: one ``NormalModes`` (ascending omega).

    Parameters
    ----------
    rigid : the n_r rigid-body modes (omega = 0), e.g. ``RigidModes.modes``.
    elastic : the N_e elastic modes (e.g. from ``moms.cbsi``), the same inputs, sensors
        and collocated rows.

    Returns
    -------
    ``NormalModes`` of n_r + N_e modes; Xi = blkdiag(Xi_r, Xi_e) (no damping coupling
    between rigid and elastic modes is identified).
    """
    if rigid.phi_inputs.shape[0] != elastic.phi_inputs.shape[0] or \
            rigid.phi_sensors.shape[0] != elastic.phi_sensors.shape[0]:
        raise ValueError(f"rigid modes have {rigid.phi_inputs.shape[0]} inputs / {rigid.phi_sensors.shape[0]} "
                         f"sensors, elastic {elastic.phi_inputs.shape[0]} / {elastic.phi_sensors.shape[0]}: "
                         "they must match")
    if not np.array_equal(np.asarray(rigid.collocated), np.asarray(elastic.collocated)):
        raise ValueError("rigid and elastic modes must have the same collocated rows")
    return NormalModes(omega_rad_s=np.concatenate([rigid.omega_rad_s, elastic.omega_rad_s]),
                       zeta=np.concatenate([rigid.zeta, elastic.zeta]),
                       phi_sensors=np.hstack([rigid.phi_sensors, elastic.phi_sensors]),
                       phi_inputs=np.hstack([rigid.phi_inputs, elastic.phi_inputs]),
                       Xi=scipy.linalg.block_diag(rigid.Xi, elastic.Xi),
                       collocated=np.asarray(elastic.collocated).copy(),
                       complexity=np.concatenate([rigid.complexity, elastic.complexity]))


def planar_rigid_shapes(node_xz_m: np.ndarray, dof_node: np.ndarray, dof_dir: np.ndarray) -> np.ndarray:
    """Rigid-body motions of a planar node set at its DOF (geometry only, not mass-normalized).

    Columns, in the order of ``RIGID_MOTION_NAMES``: unit x translation, unit z translation,
    and a unit (1 rad) rotation about the centroid (x_c, z_c) of the nodes that carry DOF,
    whose displacement at (x, z) is (-(z - z_c), x - x_c).

    Parameters
    ----------
    node_xz_m : (n_nodes, 2) node coordinates x, z, m.
    dof_node : (n_dof,) node index of each DOF.
    dof_dir : (n_dof,) 0 for an x DOF, 1 for a z DOF.

    Returns
    -------
    (n_dof, 3) array: m per m (translations) and m per rad (rotation).
    """
    xz = np.asarray(node_xz_m, dtype=float)[np.asarray(dof_node, dtype=int)]
    d = np.asarray(dof_dir, dtype=int)
    centre = np.unique(xz, axis=0).mean(axis=0)
    rel = xz - centre
    rot = np.where(d == 0, -rel[:, 1], rel[:, 0])
    return np.column_stack([(d == 0).astype(float), (d == 1).astype(float), rot])


def unreached_rigid_motion(shapes_at_inputs: np.ndarray, centre_xz_m) -> str | None:
    """The rigid-body motion no input reaches, in words, or ``None`` if the inputs reach all.

    The inputs reach every rigid-body motion iff the rigid modes' input matrix
    Phi_r,u (n_u x 3, rows of ``planar_rigid_shapes`` at the actuator DOF) has rank 3;
    a null vector (a, b, c) of it is a motion no force combination excites:
    a translation along (a, b) if c = 0, otherwise a rotation about the point
    (x_c - b / c, z_c + a / c).

    Parameters
    ----------
    shapes_at_inputs : (n_u, 3) rigid shapes at the input DOF (columns as ``RIGID_MOTION_NAMES``).
    centre_xz_m : (2,) the rotation centre used for the third column, m.

    Returns
    -------
    str or None
    """
    p = np.asarray(shapes_at_inputs, dtype=float)
    _, s, vt = np.linalg.svd(p, full_matrices=True)
    s_full = np.zeros(3)
    s_full[:s.size] = s
    scale = max(1.0, float(np.abs(p).max()))
    weak = np.flatnonzero(s_full <= REACH_RTOL * scale)
    if not weak.size:
        return None
    a, b, c = vt[weak[0]]
    if abs(c) <= REACH_RTOL * max(abs(a), abs(b)):
        if abs(b) <= REACH_RTOL * abs(a):
            return RIGID_MOTION_NAMES[0]
        if abs(a) <= REACH_RTOL * abs(b):
            return RIGID_MOTION_NAMES[1]
        return f"translation along (x, z) = ({a / np.hypot(a, b):.3g}, {b / np.hypot(a, b):.3g})"
    x0, z0 = float(centre_xz_m[0] - b / c), float(centre_xz_m[1] + a / c)
    return f"rotation about (x, z) = ({x0:.3g}, {z0:.3g}) m"


#: Rigid-body modes of a free planar body: two translations and one rotation.
PLANAR_RIGID_MODES = len(RIGID_MOTION_NAMES)
