"""Parametric planar truss: geometry, hand-assembled mass and stiffness, and MJCF.

This module is pure numpy (no MuJoCo import): the hand assembly here is the
independent truth that the MuJoCo linearization is checked against, and the
``moms`` tests use it as a source of exact modes.

The truss lies in the world x-z plane (x along the span, z up). Every free node
has two translational DOF, ``<node>_x`` and ``<node>_z``. Bars are axial springs
of stiffness EA/L; bar mass is lumped half to each end node, added to the nodal
(joint) mass, so the mass matrix is diagonal, as MuJoCo's point-mass bodies are.

References
----------
The seed paper, Sec. V: "a planar truss ... using only truss elements and
translational DOF for a total of 36 physical DOF", with three force inputs with
collocated velocity sensors and three noncollocated velocity sensors (its Fig. 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

#: Default number of bays: 9 bays, 20 nodes, 2 fixed -> 36 DOF (paper Sec. V).
DEFAULT_N_BAYS = 9
#: Bay length and truss height, m.
DEFAULT_BAY_LENGTH_M = 1.0
DEFAULT_HEIGHT_M = 1.0
#: Bar axial stiffness EA, N (an aluminium tube of ~0.11 cm^2 section).
DEFAULT_EA_N = 7.5e5
#: Bar mass per unit length, kg/m (same tube, 2700 kg/m^3).
DEFAULT_BAR_DENSITY_KG_M = 0.03
#: Mass of each node (joint hardware), kg.
DEFAULT_NODE_MASS_KG = 1.0

BAR_PATTERNS = ("diagonal", "alternating", "x-braced")
DIRECTIONS = ("x", "z")

#: Rigid-body modes (free-free) have omega below this, rad/s; they get no damping.
RIGID_OMEGA_RAD_S = 1e-3
#: Number of significant digits written to MJCF; %.17g round-trips doubles.
_MJCF_DIGITS = 17


def node_names(n_bays: int) -> tuple[str, ...]:
    """Node names: bottom chord ``b0..bN``, then top chord ``t0..tN``."""
    return tuple(f"b{i}" for i in range(n_bays + 1)) + tuple(f"t{i}" for i in range(n_bays + 1))


@dataclass(frozen=True)
class TrussSpec:
    """Everything that defines the truss, in SI units.

    Parameters
    ----------
    n_bays : number of bays along x.
    bay_length_m, height_m : bay length and truss height, m.
    pattern : diagonal bracing, one of ``BAR_PATTERNS``: ``"diagonal"`` (each bay
        braced from bottom-left to top-right; statically determinate),
        ``"alternating"`` (direction alternates bay by bay), ``"x-braced"``
        (both diagonals; redundant).
    ea_n : bar axial stiffness EA, N.
    bar_density_kg_m : bar mass per length, kg/m, lumped half to each end.
    node_mass_kg : mass of every node, kg.
    fixed_nodes : names of pinned nodes (empty: free-free).
    actuators : ``(node, direction)`` of each force input; each has a collocated
        velocity sensor, which comes first in the sensor list.
    extra_sensors : ``(node, direction)`` of each noncollocated velocity sensor.
    """

    n_bays: int = DEFAULT_N_BAYS
    bay_length_m: float = DEFAULT_BAY_LENGTH_M
    height_m: float = DEFAULT_HEIGHT_M
    pattern: str = "diagonal"
    ea_n: float = DEFAULT_EA_N
    bar_density_kg_m: float = DEFAULT_BAR_DENSITY_KG_M
    node_mass_kg: float = DEFAULT_NODE_MASS_KG
    fixed_nodes: tuple[str, ...] = ("b0", "t0")
    actuators: tuple[tuple[str, str], ...] = (("t9", "z"), ("b6", "z"), ("t3", "z"))
    extra_sensors: tuple[tuple[str, str], ...] = (("b9", "x"), ("t7", "z"), ("b4", "z"))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the bad field and what would be valid."""
        if not isinstance(self.n_bays, int) or self.n_bays < 1:
            raise ValueError(f"truss.n_bays = {self.n_bays!r}: must be an integer >= 1")
        for key in ("bay_length_m", "height_m", "ea_n", "node_mass_kg"):
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"truss.{key} = {v!r}: must be a finite number > 0")
        if not np.isfinite(self.bar_density_kg_m) or self.bar_density_kg_m < 0:
            raise ValueError(f"truss.bar_density_kg_m = {self.bar_density_kg_m!r}: must be >= 0")
        if self.pattern not in BAR_PATTERNS:
            raise ValueError(f"truss.pattern = {self.pattern!r}: must be one of {BAR_PATTERNS}")
        names = node_names(self.n_bays)
        for n in self.fixed_nodes:
            if n not in names:
                raise ValueError(f"truss.fixed_nodes: {n!r} is not a node; nodes are {names[0]}..{names[-1]}")
        if len(set(self.fixed_nodes)) != len(self.fixed_nodes):
            raise ValueError(f"truss.fixed_nodes = {list(self.fixed_nodes)}: a node is listed twice")
        seen = set()
        for key in ("actuators", "extra_sensors"):
            for node, direction in getattr(self, key):
                if node not in names:
                    raise ValueError(f"truss.{key}: node {node!r} does not exist; nodes are b0..b{self.n_bays}, t0..t{self.n_bays}")
                if node in self.fixed_nodes:
                    what = "an actuator" if key == "actuators" else "a sensor"
                    raise ValueError(f"truss.{key}: node {node!r} is fixed (truss.fixed_nodes); {what} must be on a free node")
                if direction not in DIRECTIONS:
                    raise ValueError(f"truss.{key}: direction {direction!r} of node {node!r} must be one of {DIRECTIONS}")
                if (node, direction) in seen:
                    raise ValueError(f"truss.{key}: DOF {node}_{direction} is used twice (actuator DOF already carry a collocated sensor)")
                seen.add((node, direction))
        if not self.actuators:
            raise ValueError("truss.actuators is empty: at least one actuator (with its collocated sensor) is needed")


@dataclass(frozen=True, eq=False)
class Truss:
    """Assembled truss.

    Attributes
    ----------
    spec : the generating ``TrussSpec``.
    node_names : (n_nodes,) names.
    node_xy : (n_nodes, 2) array, m; columns are world x and z.
    bars : (n_bars, 2) int array of node indices.
    dof_names : (n_dof,) free DOF names ``<node>_<x|z>``, in MuJoCo joint order.
    dof_node : (n_dof,) node index of each DOF; dof_dir : (n_dof,) 0 for x, 1 for z.
    M : (n_dof, n_dof) lumped (diagonal) mass matrix, kg.
    K : (n_dof, n_dof) stiffness matrix, N/m, assembled from EA/L e e^T.
    actuator_names, sensor_names : names of inputs and velocity outputs.
    node_mass_kg : (n_nodes,) lumped mass of each node (node mass + half of each attached bar), kg.
    B_force : (n_dof, n_u) force influence matrix (unit force at the DOF).
    C_vel : (n_y, n_dof) velocity selection matrix (collocated sensors first).
    """

    spec: TrussSpec
    node_names: tuple[str, ...]
    node_xy: np.ndarray
    bars: np.ndarray
    dof_names: tuple[str, ...]
    dof_node: np.ndarray
    dof_dir: np.ndarray
    M: np.ndarray
    K: np.ndarray
    actuator_names: tuple[str, ...]
    sensor_names: tuple[str, ...]
    B_force: np.ndarray
    C_vel: np.ndarray
    bar_stiffness_n_m: np.ndarray = field(repr=False)
    node_mass_kg: np.ndarray = field(repr=False)

    @property
    def n_dof(self) -> int:
        return len(self.dof_names)

    @property
    def actuator_dof(self) -> np.ndarray:
        """(n_u,) DOF index of each force input (the nonzero row of each B_force column)."""
        return np.argmax(np.abs(self.B_force), axis=0)

    @property
    def sensor_dof(self) -> np.ndarray:
        """(n_y,) DOF index of each velocity sensor (the nonzero column of each C_vel row)."""
        return np.argmax(np.abs(self.C_vel), axis=1)

    @property
    def collocated_rows(self) -> tuple[int, ...]:
        """(n_u,) output row of the sensor at each actuator's DOF, in actuator order.

        Derived from B and C (not from names or list positions): the feedback sets of
        ``moms.lqg.feedback_sets`` come from this.
        """
        sensor_dof = self.sensor_dof.tolist()
        return tuple(sensor_dof.index(int(a)) for a in self.actuator_dof)

    def dof_index(self, node: str, direction: str) -> int:
        return self.dof_names.index(f"{node}_{direction}")


def _bar_list(spec: TrussSpec) -> list[tuple[int, int]]:
    nb = spec.n_bays
    bot = lambda i: i  # noqa: E731
    top = lambda i: nb + 1 + i  # noqa: E731
    bars = [(bot(i), bot(i + 1)) for i in range(nb)]
    bars += [(top(i), top(i + 1)) for i in range(nb)]
    bars += [(bot(i), top(i)) for i in range(nb + 1) if not _both_fixed(spec, bot(i), top(i))]
    for i in range(nb):
        if spec.pattern == "diagonal" or (spec.pattern == "alternating" and i % 2 == 0):
            bars.append((bot(i), top(i + 1)))
        elif spec.pattern == "alternating":
            bars.append((top(i), bot(i + 1)))
        else:  # x-braced
            bars += [(bot(i), top(i + 1)), (top(i), bot(i + 1))]
    return bars


def _both_fixed(spec: TrussSpec, i: int, j: int) -> bool:
    names = node_names(spec.n_bays)
    return names[i] in spec.fixed_nodes and names[j] in spec.fixed_nodes


def build_truss(spec: TrussSpec | None = None) -> Truss:
    """Assemble the truss of ``spec`` by hand (the independent truth).

    A bar between nodes i, j with unit vector e from i to j contributes
    (EA/L) [e; -e][e; -e]^T to K over the DOF (i_x, i_z, j_x, j_z).
    """
    spec = spec or TrussSpec()
    spec.validate()
    names = node_names(spec.n_bays)
    nb = spec.n_bays
    xy = np.array([(i * spec.bay_length_m, 0.0) for i in range(nb + 1)]
                  + [(i * spec.bay_length_m, spec.height_m) for i in range(nb + 1)])
    bars = np.array(_bar_list(spec), dtype=int)
    n_nodes = len(names)
    k_all = np.zeros((2 * n_nodes, 2 * n_nodes))
    node_mass = np.full(n_nodes, spec.node_mass_kg)
    stiff = np.empty(len(bars))
    for b, (i, j) in enumerate(bars):
        d = xy[j] - xy[i]
        length = float(np.hypot(*d))
        e = d / length
        stiff[b] = spec.ea_n / length
        v = np.concatenate([-e, e])
        idx = [2 * i, 2 * i + 1, 2 * j, 2 * j + 1]
        k_all[np.ix_(idx, idx)] += stiff[b] * np.outer(v, v)
        node_mass[[i, j]] += 0.5 * spec.bar_density_kg_m * length
    free_nodes = [i for i, n in enumerate(names) if n not in spec.fixed_nodes]
    free = [2 * i + a for i in free_nodes for a in (0, 1)]
    dof_names = tuple(f"{names[k // 2]}_{DIRECTIONS[k % 2]}" for k in free)
    K = k_all[np.ix_(free, free)]
    M = np.diag(np.repeat(node_mass, 2)[free])
    act = tuple(f"{n}_{d}" for n, d in spec.actuators)
    sens = act + tuple(f"{n}_{d}" for n, d in spec.extra_sensors)
    B = np.zeros((len(free), len(act)))
    for k, name in enumerate(act):
        B[dof_names.index(name), k] = 1.0
    C = np.zeros((len(sens), len(free)))
    for k, name in enumerate(sens):
        C[k, dof_names.index(name)] = 1.0
    return Truss(
        spec=spec, node_names=names, node_xy=xy, bars=bars, dof_names=dof_names,
        dof_node=np.array([k // 2 for k in free]), dof_dir=np.array([k % 2 for k in free]),
        M=M, K=K, actuator_names=tuple(f"u_{a}" for a in act),
        sensor_names=tuple(f"v_{s}" for s in sens), B_force=B, C_vel=C,
        bar_stiffness_n_m=stiff, node_mass_kg=node_mass,
    )


def _g(x: float) -> str:
    return f"{x:.{_MJCF_DIGITS}g}"


def to_mjcf(truss: Truss, *, model_name: str = "truss") -> str:
    """MJCF text of the truss: slide-joint point masses and spatial-tendon bars.

    No damping is written here: the modal damping depends on the configured
    damping ratio and is added at load time (``harness.sim.plant``). Gravity and
    contact are off; the integrator and time step are set at load time too.
    """
    spec = truss.spec
    names = truss.node_names
    node_mass = truss.node_mass_kg
    lines = [f'<mujoco model="{model_name}">',
             "  <!-- generated by harness.sim.truss; do not edit (harness generate-models) -->",
             '  <compiler angle="radian"/>',
             '  <option timestep="0.0001" gravity="0 0 0" integrator="RK4">',
             '    <flag contact="disable"/>',
             "  </option>",
             "  <worldbody>"]
    for i, n in enumerate(names):
        x, z = truss.node_xy[i]
        if n in spec.fixed_nodes:
            lines.append(f'    <site name="s_{n}" pos="{_g(x)} 0 {_g(z)}" size="0.04" rgba="0.2 0.2 0.2 1"/>')
            continue
        lines += [f'    <body name="{n}" pos="{_g(x)} 0 {_g(z)}">',
                  f'      <joint name="{n}_x" type="slide" axis="1 0 0"/>',
                  f'      <joint name="{n}_z" type="slide" axis="0 0 1"/>',
                  f'      <inertial pos="0 0 0" mass="{_g(node_mass[i])}" diaginertia="1e-4 1e-4 1e-4"/>',
                  f'      <site name="s_{n}" size="0.03"/>',
                  "    </body>"]
    lines += ["  </worldbody>", "  <tendon>"]
    for b, (i, j) in enumerate(truss.bars):
        lines.append(f'    <spatial name="bar{b}" stiffness="{_g(truss.bar_stiffness_n_m[b])}" damping="0" width="0.01">'
                     f'<site site="s_{names[i]}"/><site site="s_{names[j]}"/></spatial>')
    lines += ["  </tendon>", "  <actuator>"]
    for a in truss.actuator_names:
        lines.append(f'    <motor name="{a}" joint="{a[2:]}" gear="1"/>')
    lines += ["  </actuator>", "  <sensor>"]
    for s in truss.sensor_names:
        lines.append(f'    <jointvel name="{s}" joint="{s[2:]}"/>')
    lines += ["  </sensor>", "</mujoco>", ""]
    return "\n".join(lines)


def normal_modes(M: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mass-normalized modes of (K, M): returns (omega_rad_s (n,), Phi (n, n)), ascending.

    Signs are fixed so that the largest-magnitude entry of each mode is positive.
    """
    lam, phi = scipy.linalg.eigh(K, M)
    lam = np.where(lam < 0, 0.0, lam)  # rigid modes: roundoff can give -1e-9
    k = np.argmax(np.abs(phi), axis=0)
    phi = phi * np.sign(phi[k, np.arange(phi.shape[1])])
    return np.sqrt(lam), phi


def modal_damping_matrix(M: np.ndarray, Phi: np.ndarray, omega_rad_s: np.ndarray,
                         zeta: np.ndarray) -> np.ndarray:
    """D = M Phi diag(2 zeta omega) Phi^T M, N s/m (so Phi^T D Phi = diag(2 zeta omega))."""
    mp = M @ Phi
    return (mp * (2.0 * zeta * omega_rad_s)) @ mp.T


#: The committed models: file name -> spec.
MODEL_FILES = {
    "truss36.xml": TrussSpec(),
    "truss_free_free.xml": TrussSpec(fixed_nodes=()),
}
