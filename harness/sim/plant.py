"""The MuJoCo truss plant: loading, modal damping, and its exact linear model (the truth).

MuJoCo is the dynamics. The truth model every later stage is scored against is
read back from MuJoCo itself: M from ``mj_fullM``, K from central finite
differences of MuJoCo's passive force ``qfrc_passive``, D the same way with
the damping callback installed, B and C from the named actuators and sensors.

Damping. The paper's structure is proportionally damped, 0.1 % on every mode
(Sec. V.A): D = M Phi diag(2 zeta omega) Phi^T M, a full 36 x 36 matrix. MuJoCo
has no full damping matrix, so D enters as a passive-force callback
(``mjcb_passive``: qfrc_passive -= D q'), which MuJoCo evaluates inside every
RK4 stage, so the damping is integrated to the same 4th order as the rest.
The callback is C (``harness/sim/_damping.c``, built when the package is
installed): the bindings install a ctypes function pointer as the raw MuJoCo
callback, so no Python runs in the physics loop (a Python callable cost
~25-30 % of the step). Its matrix sits in one process-global slot, like
``mjcb_passive`` itself.
Two alternatives were measured and rejected (36-DOF truss, this machine):
``qfrc_applied = -D q'`` held over each step is first order in the damping and
gave 2.4 % rms impulse-response error with RK4 at h = 1e-4 s (vs 0.09 % with the
callback); one fixed tendon per mode with damping 2 zeta omega is exact but
made ``mj_step`` 10x slower (sparse tendon Jacobian assembly).

Integrator. RK4 at h = 1e-4 s: its frequency error (omega h)^4/120 is 1e-5 at
the top mode (290 Hz), while semi-implicit Euler's (omega h)^2/24 = 0.14 %
would bias the identified frequencies beyond the 0.1 % the identification is
judged by. ``mjcb_passive`` is process-global: ``modal_damping`` installs it for
a ``with`` block only and always removes it.
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from harness.sim.truss import RIGID_OMEGA_RAD_S, Truss, modal_damping_matrix, normal_modes
from moms.types import SecondOrderModel

#: Central-difference step for K = -d(qfrc_passive)/dq, m. The passive force
#: is linear in q up to the geometric term O(q/L); at 1e-6 m the truncation
#: error is ~1e-12 relative and rounding ~1e-10.
FD_STEP_M = 1e-6
#: MuJoCo integrators by the names ``harness.config.INTEGRATORS`` accepts.
MJ_INTEGRATORS = {"RK4": mujoco.mjtIntegrator.mjINT_RK4,
                  "Euler": mujoco.mjtIntegrator.mjINT_EULER,
                  "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}
#: The MuJoCo library in the ``mujoco`` package (Linux, macOS, Windows names); its
#: ``mju_error`` is how the native callback reports a model it cannot damp.
MJ_LIBRARY_GLOBS = ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll")
REBUILD_HINT = "install the package with `python3 -m pip install -e .` (it compiles harness/sim/_damping.c)"


@dataclass(frozen=True, eq=False)
class NativeDamping:
    """The C side of ``modal_damping`` (``harness/sim/_damping.c``), reached through ctypes.

    Attributes
    ----------
    passive : ``harness_passive(const mjModel*, mjData*)``, the ``mjcb_passive`` callback;
        a ctypes function pointer, which ``mujoco.set_mjcb_passive`` installs as the raw C
        callback (no GIL, no Python per call).
    set_matrix : ``harness_damping_set(const double* D, int n, error)``: copies the
        row-major n x n D into the process's one slot; returns 0, -1 (n outside
        1 .. ``max_dof``) or -2 (no memory).
    clear : ``harness_damping_clear()``: empties the slot.
    max_dof : the largest n the slot takes.
    mju_error : MuJoCo's ``mju_error``, handed to ``set_matrix``: a model whose nv is not n
        then raises ``mujoco.FatalError`` out of ``mj_step`` instead of reading past D.
    """

    passive: ctypes._CFuncPtr
    set_matrix: ctypes._CFuncPtr
    clear: ctypes._CFuncPtr
    max_dof: int
    mju_error: ctypes._CFuncPtr


def load_native_damping() -> NativeDamping:
    """Load the compiled callback and check it was built against the running MuJoCo.

    Raises
    ------
    ImportError : the extension is not built (the package was not installed, or a
        compiler was missing at install time), or it was built against other MuJoCo
        headers (struct layout): both are fixed by reinstalling.
    """
    try:
        from harness.sim import _damping  # lazy: a missing build is reported with its fix
    except ImportError as exc:
        raise ImportError(f"harness.sim._damping (the native modal-damping callback) is missing: {REBUILD_HINT}") \
            from exc
    lib = ctypes.CDLL(_damping.__file__)
    lib.harness_mj_version.restype = ctypes.c_int
    built, running = lib.harness_mj_version(), mujoco.mj_version()
    if built != running:
        raise ImportError(f"harness.sim._damping was built against MuJoCo headers {built}, "
                          f"but MuJoCo {running} is running: {REBUILD_HINT}")
    mj_dir = Path(mujoco.__file__).parent
    found = [p for pattern in MJ_LIBRARY_GLOBS for p in sorted(mj_dir.glob(pattern))]
    if not found:
        raise ImportError(f"no MuJoCo library matching {MJ_LIBRARY_GLOBS} in {mj_dir}")
    mju_error = ctypes.CDLL(str(found[0])).mju_error  # already loaded by mujoco: the same library
    lib.harness_passive.restype = None
    lib.harness_passive.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.harness_damping_set.restype = ctypes.c_int
    lib.harness_damping_set.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_int, ctypes.c_void_p]
    lib.harness_damping_clear.restype = None
    lib.harness_damping_clear.argtypes = []
    lib.harness_damping_max_dof.restype = ctypes.c_int
    return NativeDamping(passive=lib.harness_passive, set_matrix=lib.harness_damping_set,
                         clear=lib.harness_damping_clear, max_dof=lib.harness_damping_max_dof(),
                         mju_error=mju_error)


#: Loaded once at import: a package without its extension fails here, with the fix in the message.
NATIVE_DAMPING = load_native_damping()


@dataclass(frozen=True, eq=False)
class Plant:
    """A compiled MuJoCo truss with modal damping.

    Attributes
    ----------
    model : ``mujoco.MjModel``.
    truss : the hand-assembled ``Truss`` it was generated from.
    zeta : (n_dof,) modal damping ratios applied (0 for rigid-body modes).
    damping_n_s_m : (n_dof, n_dof) damping matrix D applied by ``modal_damping``.
    dof_adr, actuator_ids, sensor_adr : MuJoCo indices found by name.
    sensor_dof : (n_y,) DOF of each (jointvel) sensor: its reading is exactly ``qvel[sensor_dof]``.
    """

    model: mujoco.MjModel
    truss: Truss
    zeta: np.ndarray
    damping_n_s_m: np.ndarray
    dof_adr: np.ndarray
    actuator_ids: np.ndarray
    sensor_adr: np.ndarray
    sensor_dof: np.ndarray

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)


@dataclass(frozen=True, eq=False)
class TruthModel:
    """Exact linear model of the MuJoCo truss, M q'' + D q' + K q = B_force u, y = C_vel q'.

    Attributes
    ----------
    M, K, D : (n_dof, n_dof) mass (kg), stiffness (N/m), damping (N s/m).
    B_force : (n_dof, n_u) force input matrix; C_vel : (n_y, n_dof) velocity outputs.
    omega_rad_s : (n_dof,) natural frequencies, ascending; Phi : (n_dof, n_dof)
        mass-normalized modes (Phi^T M Phi = I, Phi^T K Phi = diag(omega^2)).
    zeta : (n_dof,) modal damping ratios.
    The first-order state space is ``second_order.state_space()`` (the one place it is assembled).
    """

    M: np.ndarray
    K: np.ndarray
    D: np.ndarray
    B_force: np.ndarray
    C_vel: np.ndarray
    omega_rad_s: np.ndarray
    Phi: np.ndarray
    zeta: np.ndarray

    @property
    def n_dof(self) -> int:
        return self.M.shape[0]

    @property
    def second_order(self) -> SecondOrderModel:
        """The model as ``moms.types.SecondOrderModel`` (its ``state_space()`` is x = [q; q'])."""
        return SecondOrderModel(M=self.M, D=self.D, K=self.K, B=self.B_force, C_vel=self.C_vel)


def load_plant(mjcf: str, truss: Truss, *, zeta: float, timestep_s: float,
               integrator: str = "RK4") -> Plant:
    """Compile the truss MJCF and compute its modal damping matrix.

    Parameters
    ----------
    mjcf : MJCF text from ``harness.sim.truss.to_mjcf`` (or the committed file).
    truss : the hand-assembled truss (its M, K define the damped modes).
    zeta : modal damping ratio of every flexible mode (paper: 0.001).
    timestep_s : physics time step, s.
    integrator : one of ``MJ_INTEGRATORS``.
    """
    if integrator not in MJ_INTEGRATORS:
        raise ValueError(f"integrator {integrator!r}: must be one of {sorted(MJ_INTEGRATORS)}")
    spec = mujoco.MjSpec.from_string(mjcf)
    spec.option.timestep = timestep_s
    spec.option.integrator = MJ_INTEGRATORS[integrator]
    model = spec.compile()
    omega, phi = normal_modes(truss.M, truss.K)
    zetas = np.where(omega > RIGID_OMEGA_RAD_S, zeta, 0.0)
    dof_adr = np.array([model.joint(n).dofadr[0] for n in truss.dof_names])
    if not np.array_equal(dof_adr, np.arange(truss.n_dof)):
        raise RuntimeError("MuJoCo DOF order differs from the truss DOF order")
    act = np.array([model.actuator(a).id for a in truss.actuator_names])
    sens = np.array([model.sensor(s).adr[0] for s in truss.sensor_names])
    for s in truss.sensor_names:
        if model.sensor(s).type[0] != mujoco.mjtSensor.mjSENS_JOINTVEL:
            raise RuntimeError(f"sensor {s!r} is not a jointvel sensor; the truss has velocity sensors only")
    sensor_dof = np.array([model.jnt_dofadr[model.sensor(s).objid[0]] for s in truss.sensor_names])
    return Plant(model=model, truss=truss, zeta=zetas,
                 damping_n_s_m=modal_damping_matrix(truss.M, phi, omega, zetas),
                 dof_adr=dof_adr, actuator_ids=act, sensor_adr=sens, sensor_dof=sensor_dof)


@contextlib.contextmanager
def modal_damping(plant: Plant) -> Iterator[None]:
    """Within the block, MuJoCo applies qfrc_passive -= D q' at every force evaluation.

    D is ``plant.damping_n_s_m`` (n_dof x n_dof, N s/m), applied by the native callback
    ``NATIVE_DAMPING.passive`` to every model stepped in this process while the block
    runs (``mjcb_passive`` is process-global); a model with another nv raises
    ``mujoco.FatalError``. Blocks cannot nest.
    """
    if mujoco.get_mjcb_passive() is not None:
        raise RuntimeError("an mjcb_passive callback is already installed; modal_damping blocks cannot nest")
    native = NATIVE_DAMPING
    D = np.ascontiguousarray(plant.damping_n_s_m, dtype=np.float64)
    n = D.shape[0]
    if D.shape != (n, n) or not 1 <= n <= native.max_dof:
        raise ValueError(f"damping matrix of shape {D.shape}: must be n x n with 1 <= n <= {native.max_dof}")
    if native.set_matrix(D.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), n,
                         ctypes.cast(native.mju_error, ctypes.c_void_p)) != 0:
        raise MemoryError(f"harness_damping_set: no memory for the {n} x {n} damping matrix")
    try:
        mujoco.set_mjcb_passive(native.passive)
        try:
            yield
        finally:
            mujoco.set_mjcb_passive(None)
    finally:
        native.clear()


def linearize(plant: Plant) -> TruthModel:
    """Read the exact linear model back from MuJoCo.

    M is ``mj_fullM``; K = -d qfrc_passive / dq by central differences at rest
    (bars with rest length = as-built length, so no geometric stiffness); D =
    -d qfrc_passive / dq' the same way (exact: the damping callback is linear);
    B_force from the actuator moment arms; C_vel from the jointvel sensors.
    """
    m = plant.model
    d = mujoco.MjData(m)
    n = m.nv
    mujoco.mj_forward(m, d)
    M = np.zeros((n, n))
    mujoco.mj_fullM(m, d, M)

    def passive(q: np.ndarray, v: np.ndarray) -> np.ndarray:
        d.qpos[:] = q
        d.qvel[:] = v
        mujoco.mj_forward(m, d)
        return d.qfrc_passive.copy()

    z = np.zeros(n)
    eye = np.eye(n)
    with modal_damping(plant):
        K, D = _passive_jacobians(passive, z, eye)

    B = np.zeros((n, m.nu))
    for k, a in enumerate(plant.actuator_ids):
        d.qpos[:] = 0
        d.qvel[:] = 0
        d.ctrl[:] = 0
        d.ctrl[a] = 1.0
        mujoco.mj_forward(m, d)
        B[:, k] = d.qfrc_actuator
    d.ctrl[:] = 0
    C = np.zeros((len(plant.sensor_adr), n))
    for j in range(n):
        d.qpos[:] = 0
        d.qvel[:] = eye[j]
        mujoco.mj_forward(m, d)
        C[:, j] = d.sensordata[plant.sensor_adr]
    omega, phi = normal_modes(M, K)
    return TruthModel(M=M, K=K, D=D, B_force=B, C_vel=C, omega_rad_s=omega, Phi=phi,
                      zeta=np.diag(phi.T @ D @ phi) / np.where(omega > RIGID_OMEGA_RAD_S, 2 * omega, np.inf))


def _passive_jacobians(passive, z: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K = -d f/dq (central differences, step FD_STEP_M) and D = -d f/dq' (exact: f is linear in q')."""
    K = np.column_stack([-(passive(e * FD_STEP_M, z) - passive(-e * FD_STEP_M, z)) / (2 * FD_STEP_M) for e in eye])
    D = np.column_stack([-(passive(z, e) - passive(z, -e)) / 2.0 for e in eye])
    return 0.5 * (K + K.T), 0.5 * (D + D.T)
