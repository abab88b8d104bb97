"""Experiment configuration: typed defaults, TOML loading with strict checks, TOML writing.

Every knob has a default here; ``harness run`` writes the fully resolved
configuration (every default spelled out) to ``config.toml`` in the run
directory. A user TOML file overrides any subset. Unknown keys, wrong types and
impossible values are rejected with a ``ConfigError`` naming the key, before any
work starts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import sys
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from harness import limits
from harness.sim import timing as timing_mod
from harness.sim import truss as truss_mod
from moms import era as era_mod
from moms import rigid as rigid_mod
from moms.lqg import FEEDBACK_NAMES, FeedbackSet, LqgWeights, feedback_sets
from moms.methods import Method
from moms.reduction import FULL_MODEL, ROM_METHODS
from moms.selection import PERSISTENCE_MIN

#: MuJoCo integrators by name (``harness.sim.plant.MJ_INTEGRATORS`` maps them).
INTEGRATORS = ("RK4", "Euler", "implicitfast")
#: Closed-loop viewer modes (``harness.io.view``).
RERUN_MODES = ("none", "save", "spawn", "serve")
#: Largest seed: numpy SeedSequence takes any int, but npz files store int64 without pickling.
MAX_SEED = 2**63 - 1
#: Largest measurement noise, as a fraction of each channel's rms (100 %).
MAX_NOISE_FRACTION = 1.0
#: Longest closed-loop simulation per case, s (about 14 h of wall time at 2k ticks/s).
MAX_SIMULATED_S = 1e5
#: A closed-loop case may also use the full identified model.
CASE_METHODS = ROM_METHODS + (FULL_MODEL,)


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type, or impossible."""


@dataclass(frozen=True)
class TrussConfig:
    """Truss geometry and I/O placement (see ``harness.sim.truss.TrussSpec``); DOF as ``<node>_<x|z>``."""

    n_bays: int = truss_mod.DEFAULT_N_BAYS
    bay_length_m: float = truss_mod.DEFAULT_BAY_LENGTH_M
    height_m: float = truss_mod.DEFAULT_HEIGHT_M
    pattern: str = "diagonal"
    ea_n: float = truss_mod.DEFAULT_EA_N
    bar_density_kg_m: float = truss_mod.DEFAULT_BAR_DENSITY_KG_M
    node_mass_kg: float = truss_mod.DEFAULT_NODE_MASS_KG
    fixed_nodes: tuple[str, ...] = ("b0", "t0")
    actuators: tuple[str, ...] = ("t9_z", "b6_z", "t3_z")
    extra_sensors: tuple[str, ...] = ("b9_x", "t7_z", "b4_z")

    def spec(self) -> truss_mod.TrussSpec:
        def split(key: str, dofs: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
            out = []
            for s in dofs:
                node, _, direction = s.rpartition("_")
                if not node:
                    raise ConfigError(f"truss.{key}: {s!r} is not a DOF name; write <node>_<x|z>, e.g. 't9_z'")
                out.append((node, direction))
            return tuple(out)

        return truss_mod.TrussSpec(
            n_bays=self.n_bays, bay_length_m=self.bay_length_m, height_m=self.height_m,
            pattern=self.pattern, ea_n=self.ea_n, bar_density_kg_m=self.bar_density_kg_m,
            node_mass_kg=self.node_mass_kg, fixed_nodes=self.fixed_nodes,
            actuators=split("actuators", self.actuators), extra_sensors=split("extra_sensors", self.extra_sensors))


@dataclass(frozen=True)
class PhysicsConfig:
    """MuJoCo settings and damping.

    ``zeta``: modal damping ratio of every flexible mode (paper: 0.1 %).
    ``timestep_s``: physics step; RK4 at 1e-4 s keeps the top-mode frequency error ~1e-5.
    """

    zeta: float = 0.001
    timestep_s: float = 1e-4
    integrator: str = "RK4"


@dataclass(frozen=True)
class ImpulseConfig:
    """Impulse tests: unit-sample ZOH force pulse of 1 N over one sample period on each input."""

    sample_rate_hz: float = 1000.0
    duration_s: float = 10.0
    noise_rms_fraction: float = 0.05


@dataclass(frozen=True)
class IdentificationConfig:
    """ERA / CBSI settings. ``order``: realization order (first-order states; paper: 70).

    ``order = 0`` chooses it from the data: 1.2 x the number of Hankel singular values above
    twice the noise floor (``moms.era.auto_order``), the usual over-specification whose
    computational modes ``moms.selection`` removes; use it for trusses other than the default
    (a 20-bay truss has 80 DOF: order 70 cannot hold its 80 modes). ``order_sweep_min/max = 0``:
    the order study runs from ``order - 30`` to ``order + 10`` (40 .. 80 at order 70); its
    realizations also give the persistence test of the physical-mode criterion.

    Hankel size in blocks (0: ``moms.era`` defaults, 200 x 2000). 400 x 4000 uses 4.4 s of
    the 10 s record: over 4 noise seeds it halved the static-completeness error of the
    identified model (mean 0.08 % vs 0.18 %) at equal frequency accuracy (<= 0.03 %),
    for ~4 s of ERA instead of ~0.6 s.

    ``residue_refit``: refit the poles and rank-one residues of the kept modes at the chosen
    order to all samples of all channels (``moms.refit``: variable projection, then weighted
    alternating least squares) before CBSI; the order study keeps ERA's own models.
    ``benchmarks/study_refit.py``, 20 noise seeds at 5 %, static completeness (Eq. 29) as the
    paper's Table 2 measures it (difference of the receptance norms; the paper: 0.0499 %):
    median 0.052 % [quartiles 0.032, 0.069], max 0.12 %, against ERA's 0.083 % [0.031, 0.129],
    max 0.26 %; as the norm of the difference 0.075 % vs 0.119 %; Kbar error 0.047 % vs
    0.073 %; largest frequency error 0.005 % vs 0.007 %; about 4 s more per run. Off by
    default: the issue's rule (on if the median reaches <= 0.05 %) is missed, narrowly (the
    median's standard error is ~0.01 %). With the TRUE poles the same residue fit gives
    0.018 % (0.048 % as error norm): the rest is the first mode's damping, which 10 s at 5 %
    noise do not pin down better. Residues alone at ERA's poles do not help (0.115 %).
    Not for free-free trusses (refused).

    ``persistence_min``: the fraction of the nearby orders of the order study (within
    ``moms.selection.PERSIST_WINDOW`` states) in which a mode must be found to be kept
    (``moms.selection.SelectionCriteria.persistence_min``); 0 (default, ``moms.selection.PERSISTENCE_MIN``):
    persistence is reported in modes.csv but is not a test (why: ``moms.selection``).
    """

    order: int = 70
    hankel_block_rows: int = 400
    hankel_block_cols: int = 4000
    order_sweep_min: int = 0
    order_sweep_max: int = 0
    order_sweep_step: int = 2
    residue_refit: bool = False
    persistence_min: float = PERSISTENCE_MIN


@dataclass(frozen=True)
class ControlConfig:
    """ROM sizes, methods, LQG weights and noise intensities, and the rho sweep (Eqs. 30-35).

    The one source of these defaults; they travel inside every design (``moms.lqg.LqgWeights``)
    and the closed loop takes its noise from the design.

    * ``rom_sizes``: first-order ROM orders N_C (the paper's Table 2: 24 and 12);
      ``table1_n_c``: largest order listed in Table 1 (the paper: 30, 15 second-order DOF).
    * ``q_weight`` Q = 0.25 I per (m/s)^2 on all outputs and ``r_weight`` R = 0.01 I per N^2,
      scaled by rho^2 (Eq. 33); ``w_intensity`` W = 1 N^2 s at the actuators and
      ``v_intensity`` V = 0.01 (m/s)^2 s on the measurements (Eq. 35): the paper's values.
    * rho grid: ``n_rho`` log-spaced values in [``rho_min``, ``rho_max``]. On the 36-DOF truss
      with the exact full-order design, sigma_y at rho = 1e-3 is within 0.04 % of its value
      at 1e-5 (the cheap-control floor) and at 1e3 within 0.07 % of open loop; the grid adds
      one decade at each end, 5 points per decade. Below rho ~ 1e-7 the CARE fails in double
      precision, so the paper's 1e-10 is not reachable.
    """

    rom_sizes: tuple[int, ...] = (24, 12)
    table1_n_c: int = 30
    methods: tuple[str, ...] = ROM_METHODS
    msm_equation: int = 28
    feedback_sets: tuple[str, ...] = FEEDBACK_NAMES
    q_weight: float = 0.25
    r_weight: float = 0.01
    w_intensity: float = 1.0
    v_intensity: float = 0.01
    rho_min: float = 1e-4
    rho_max: float = 1e4
    n_rho: int = 41

    @property
    def weights(self) -> LqgWeights:
        """The LQG weights and noise intensities of Eqs. 33 and 35."""
        return LqgWeights(q_weight=self.q_weight, r_weight=self.r_weight, w_intensity=self.w_intensity,
                          v_intensity=self.v_intensity)

    @property
    def rhos(self) -> np.ndarray:
        """(n_rho,) the rho grid, log-spaced from ``rho_min`` to ``rho_max``."""
        return np.logspace(np.log10(self.rho_min), np.log10(self.rho_max), self.n_rho)


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Time-domain closed loop in MuJoCo: cases as ``"<method>:<n_c>:<feedback>"``.

    Every case also runs the exact linear sampled loop (the "twin") on the same noise;
    the reported ``estimate`` is the analytic sampled value plus the paired MuJoCo - twin
    difference (``harness.stages.closed_loop``).

    ``duration_s = 0`` (default) chooses the simulated time per case: the longer of the
    time at which the predicted standard error (``moms.statistics``) of MuJoCo's *own*
    time averages of sigma_y and sigma_u reaches ``target_rel_se``, and ten slowest
    closed-loop time constants (``harness.stages.closed_loop.MIN_RUN_TIME_CONSTANTS``: the
    slowest mode's correlation), capped at ``max_duration_s``; a positive value fixes it. ``target_rel_se`` is
    therefore not the error of the combined estimate, which has no analytic prediction
    (it is the variance of what MuJoCo adds to the linear truth): on the default truss
    at the paper's noise level that error is ~1/200 of the plain one for sigma_y and
    ~1/700 for sigma_u (measured), so the default cases (tau = 7 s: 70 s simulated)
    reach a combined relative standard error of ~0.03 %, well inside 0.5 %.
    ``rho = 0.1`` is mid-range: sigma_y is half-way down its transition (Figs. 6-7).
    ``start``: ``"stationary"`` draws the initial state of MuJoCo and the twin from the
    loop's stationary distribution (no burn-in needed), ``"rest"`` starts at rest.
    ``burn_in_s``: simulated but unused time before the measurement. From a
    stationary start it is exactly this (default none); from rest it is a minimum,
    extended to three slowest closed-loop time constants.
    ``n_batches``: batch means of the MuJoCo - twin difference (and the reported raw SE of
    MuJoCo's averages); batches shorter than the correlation time of |y|^2 (seconds for the
    truss's 0.1 %-damped modes) are corrected by the exact batch-means bias of the twin's own
    series (``harness.stages.closed_loop``). 30 batches: the SE is uncertain by ~13 %.
    ``delay_ticks``: 0 (default) or 1, a computational delay: u computed from z_k is applied at
    tick k + 1 (``moms.delay``); the analysis and the linear twin include it. ``delay_aware_design``:
    the LQG controller designed for that delay (LQR gain on the one-step state prediction,
    ``moms.delay.delay_aware_design``); needs ``delay_ticks = 1``.
    ``rerun``: ``"none"`` (default: the MCAP is the record; ``harness replay X.mcap --save X.rrd``
    writes the Rerun file on demand, the same view), ``"save"`` (an .rrd beside each MCAP, about
    +30 MB per case), ``"spawn"`` or ``"serve"`` (live viewers).
    ``long_twin_rel_se``: exact standard error, relative to sigma, of the long run of the linear twin
    alone that checks the sampled analytic covariance (``harness.sim.long_twin``); 0.5 %.
    ``fail_on_check``: ``harness run`` / ``harness simulate`` exit with status 3 when a validation
    check failed (after writing everything); ``false`` lets a study run on (the verdicts are
    still written).
    """

    cases: tuple[str, ...] = ("MOMS:24:collocated", "MOMS:12:collocated", "BR:24:collocated")
    rho: float = 0.1
    controller_rate_hz: float = 1000.0
    start: str = "stationary"
    burn_in_s: float = 0.0
    duration_s: float = 0.0
    target_rel_se: float = 0.07
    max_duration_s: float = 600.0
    n_batches: int = 30
    rerun: str = "none"
    long_twin_rel_se: float = 0.005
    fail_on_check: bool = True
    delay_ticks: int = 0
    delay_aware_design: bool = False


@dataclass(frozen=True)
class Config:
    """The whole experiment. ``seed`` seeds every random draw (via ``numpy.random.SeedSequence``).

    ``workers``: processes for independent jobs (the LQG sweeps and the closed-loop cases;
    ``harness.parallel``) and C threads of the impulse rollouts; 0 means one per core (threads:
    one per input, at most one per core). Results do not depend on it.
    """

    seed: int = 20261213
    workers: int = 0
    stages: tuple[str, ...] = ("plant", "impulse", "identify", "control", "closed_loop")
    truss: TrussConfig = field(default_factory=TrussConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    impulse: ImpulseConfig = field(default_factory=ImpulseConfig)
    identification: IdentificationConfig = field(default_factory=IdentificationConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)


STAGES = Config().stages


def _check_type(key: str, value: object, tp: object) -> object:
    """Coerce ``value`` to annotation ``tp`` or raise ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        (elem, _) = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} = {value!r}: must be a list")
        return tuple(_check_type(f"{key}[{i}]", v, elem) for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} = {value!r}: must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r}: must be finite")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r}: must be an integer")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: must be a string")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: must be true or false")
        return value
    raise TypeError(f"unsupported config type {tp} for {key}")  # programming error


def _build(cls: type, data: dict, prefix: str) -> object:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"[{prefix.rstrip('.')}]" if prefix else "top level"
        raise ConfigError(f"unknown key {prefix + unknown[0]!r} in {where}; valid keys: {', '.join(sorted(names))}")
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{name} must be a table [{prefix}{name}]")
            kwargs[name] = _build(tp, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_type(f"{prefix}{name}", value, tp)
    return cls(**kwargs)


def config_from_dict(data: dict, *, stages: tuple[str, ...] | None = None) -> Config:
    """Build and validate a Config from a (TOML-shaped) dict; missing keys take defaults.

    ``stages`` replaces the configured stages before validation (``harness run --stages``),
    since what is valid depends on the stages that will run.
    """
    cfg = _build(Config, data, "")
    if stages is not None:
        cfg = dataclasses.replace(cfg, stages=tuple(stages))
    validate(cfg)
    return cfg


def load_config(path: str | Path | None, *, stages: tuple[str, ...] | None = None) -> Config:
    """Load a TOML config file (``None``: the built-in default experiment); see ``config_from_dict``.

    Parameters
    ----------
    path : the TOML file, or ``None`` for the defaults.
    stages : replaces the configured stages before validation.
    """
    if path is None:
        return config_from_dict({}, stages=stages)
    try:
        p = limits.input_file(path, what="config file")  # a FIFO, socket or device is refused unopened
    except limits.LimitError as exc:
        raise ConfigError(str(exc)) from None
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"config file {str(p)!r} cannot be read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text (byte {exc.start}); TOML files are UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from None
    return config_from_dict(data, stages=stages)


def has_display() -> bool:
    """Whether a native window can be opened (X11 or Wayland; always on macOS/Windows)."""
    if sys.platform != "linux":
        return True
    return any(os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


def _finite_floats(cfg: Config) -> None:
    """Every float of every section is finite (TOML may say inf/nan; CLI overrides too)."""
    for sec in dataclasses.fields(cfg):
        v = getattr(cfg, sec.name)
        if not dataclasses.is_dataclass(v):
            continue
        for f in dataclasses.fields(v):
            x = getattr(v, f.name)
            if isinstance(x, float) and not math.isfinite(x):
                raise ConfigError(f"{sec.name}.{f.name} = {x!r}: must be a finite number")


def _positive(key: str, v: float) -> None:
    if not v > 0:
        raise ConfigError(f"{key} = {v!r}: must be > 0")


def _steps_per_period(key: str, period_s: float, timestep_s: float) -> None:
    """``harness.sim.timing.steps_per_period``, its ValueError as a ConfigError."""
    try:
        timing_mod.steps_per_period(key, period_s, timestep_s)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _check_free_free(cfg: Config, t: truss_mod.Truss) -> None:
    """A free-free truss (no fixed nodes): the inputs must reach every rigid-body motion; no closed loop.

    The rigid-body motions come from the geometry (x and z translation, in-plane rotation of
    the node set, ``moms.rigid.planar_rigid_shapes``): physics of the configured structure.
    ERA sees a rigid-body mode only if some input excites it (rank of the rigid modes' input
    matrix, ``moms.rigid.unreached_rigid_motion``): checked when the stages identify (the
    plant and impulse stages simulate any free-free truss). The closed loop is refused: with
    velocity-only feedback (Eqs. 30-35) no force restrains the rigid-body displacements, so
    in MuJoCo the truss's position and attitude random-walk under the disturbance, and a
    finite rotation turns the bars against the world-frame slide joints and actuator forces,
    which the linear truth and the compensator do not model.
    """
    shapes = rigid_mod.planar_rigid_shapes(t.node_xy, t.dof_node, t.dof_dir)
    centre = np.unique(t.node_xy[t.dof_node], axis=0).mean(axis=0)
    missing = rigid_mod.unreached_rigid_motion(shapes[t.actuator_dof], centre)
    if missing is not None and "identify" in cfg.stages:
        raise ConfigError(f"truss.actuators = {list(cfg.truss.actuators)}: with truss.fixed_nodes = [] (free-free) "
                          f"no input reaches the rigid-body {missing}, so it cannot be identified; add an actuator "
                          f"that moves it (e.g. a horizontal one, '<node>_x')")
    if "closed_loop" in cfg.stages and cfg.closed_loop.cases:
        raise ConfigError(f"closed_loop.cases = {list(cfg.closed_loop.cases)}: a free-free truss (truss.fixed_nodes = "
                          "[]) cannot run in the closed loop: velocity feedback does not restrain its rigid-body "
                          "displacements, so it drifts and turns (leaving the linear model); end the stages with "
                          "\"control\" or set closed_loop.cases = []")


def validate(cfg: Config) -> None:
    """Check every value that can be checked before work starts; raise ConfigError.

    Sizes too (``harness.limits``): worker counts, the truss size, the physics step, the
    ERA order and Hankel memory, record and grid sizes, float magnitudes.
    """
    try:
        _validate(cfg)
    except limits.LimitError as exc:
        raise ConfigError(str(exc)) from None


#: Most rho values of the sweep (a design per value, per ROM and feedback set).
MAX_N_RHO = 1000
#: Most batches of the batch-means standard error.
MAX_N_BATCHES = 10_000
#: Arrays of the impulse stage per sample and channel pair: the clean, noisy and exact records and one copy.
IMPULSE_ARRAYS = 4


def _magnitudes(cfg: Config) -> None:
    for sec in dataclasses.fields(cfg):
        v = getattr(cfg, sec.name)
        if dataclasses.is_dataclass(v):
            for f in dataclasses.fields(v):
                x = getattr(v, f.name)
                if isinstance(x, float):
                    limits.check_magnitude(f"{sec.name}.{f.name}", x)


def _check_era_size(cfg: Config, *, n_t: int, n_y: int, n_in: int) -> None:
    """The ERA order and Hankel size against ``harness.limits`` (before the order sweep is even listed)."""
    idc = cfg.identification
    try:
        alpha, beta = era_mod.hankel_size((n_t, n_y, n_in), n_block_rows=idc.hankel_block_rows or None,
                                          n_block_cols=idc.hankel_block_cols or None)
    except ValueError:
        return  # the Hankel/record checks below name the problem
    big_r, big_c = alpha * n_y, beta * n_in
    top = max(idc.order, idc.order_sweep_max or idc.order + 10) if idc.order else min(big_r, big_c)
    if idc.order:
        limits.check_era(hankel_rows=big_r, hankel_cols=big_c, max_order=top,
                         key=f"identification.order = {idc.order} (order study up to {top})")
    limits.check_era(hankel_rows=big_r, hankel_cols=big_c, max_order=min(top, limits.MAX_ERA_ORDER),
                     key=f"identification.hankel_block_rows/cols = {alpha}/{beta}")
    if idc.order and top > min(big_r, big_c):
        raise ConfigError(f"identification.order = {idc.order}: the order study reaches {top}, above the Hankel rank "
                          f"bound min({alpha} x {n_y}, {beta} x {n_in}) = {min(big_r, big_c)}; use a lower order or "
                          "more Hankel block rows/columns")


def check_rom_order(key: str, n_c: int, *, n_u: int, max_order: int, order_name: str) -> None:
    """The size rule of a MOMS ROM (Eq. 24): N_C even, >= 2 n_u + 2 and <= the model's order.

    MOMS keeps the n_u actuator DOF q_m and N_C / 2 - n_u residual modes (Eq. 24); at least one
    residual mode makes it more than the static (Guyan) reduction. The rule of ``control.rom_sizes``,
    of the MOMS closed-loop cases (``closed_loop.cases``) and of the cases run against an identified
    model (``harness.run.check_cases``).

    Parameters
    ----------
    key : what N_C comes from, for the message.
    n_c : the ROM order N_C, first-order states.
    n_u : number of actuators.
    max_order : the order of the model it is cut from; 0: not bounded (automatic ERA order).
    order_name : what ``max_order`` is, for the message.

    Raises
    ------
    ConfigError : N_C breaks the rule.
    """
    lo = 2 * n_u + 2  # Eq. (24) with one residual mode
    if n_c % 2 or n_c < lo or (max_order and n_c > max_order):
        bound = f" and <= {order_name} = {max_order}" if max_order else ""
        raise ConfigError(f"{key}: N_C = {n_c} must be even, >= {lo} (the {n_u} actuator DOF plus one residual "
                          f"mode, Eq. 24){bound}")


def _validate(cfg: Config) -> None:
    """Every section in turn (``validate``); each check names its key."""
    _validate_top_level(cfg)
    t = _validated_truss(cfg)
    n_t = _validate_physics_and_impulse(cfg, t)
    _validate_identification(cfg, t, n_t=n_t)
    fb_rows = feedback_sets(t.collocated_rows, t.C_vel.shape[0])
    _validate_control(cfg, fb_rows)
    _validate_closed_loop(cfg, fb_rows)


def _validate_top_level(cfg: Config) -> None:
    """Seed, floats, workers, the truss size ERA can realize, and the stages."""
    if not 0 <= cfg.seed <= MAX_SEED:
        raise ConfigError(f"seed = {cfg.seed}: must be in 0 .. 2**63 - 1 = {MAX_SEED}")
    _finite_floats(cfg)
    _magnitudes(cfg)
    if cfg.workers < 0:
        raise ConfigError(f"workers = {cfg.workers}: must be >= 0 (0: one per core)")
    limits.check_workers(cfg.workers, key="workers")
    n_dof_max = 4 * (cfg.truss.n_bays + 1)  # two DOF per node, two nodes per bay end
    if n_dof_max > limits.MAX_ERA_ORDER // 2:
        raise ConfigError(f"truss.n_bays = {cfg.truss.n_bays}: a truss of up to {n_dof_max} DOF has more modes than "
                          f"ERA can realize here (order <= {limits.MAX_ERA_ORDER}: {limits.MAX_ERA_ORDER // 2} DOF); "
                          f"at most {limits.MAX_ERA_ORDER // 8 - 1} bays")
    for s in cfg.stages:
        if s not in STAGES:
            raise ConfigError(f"stages: {s!r} is not a stage; valid stages, in order: {', '.join(STAGES)}")
    if list(cfg.stages) != list(STAGES[: len(cfg.stages)]) or not cfg.stages:
        raise ConfigError(f"stages = {list(cfg.stages)}: must be a non-empty prefix of {list(STAGES)} "
                          "(each stage needs the ones before it)")


def _validated_truss(cfg: Config) -> truss_mod.Truss:
    """The configured truss, built (its errors as ConfigError), free-free rules checked."""
    try:
        spec = cfg.truss.spec()
        t = truss_mod.build_truss(spec)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not cfg.truss.fixed_nodes:
        _check_free_free(cfg, t)
    return t


def _validate_physics_and_impulse(cfg: Config, t: truss_mod.Truss) -> float:
    """Damping, physics step and integrator; the impulse record against the truss's modes and memory.

    Returns
    -------
    n_t = duration x sample rate (samples after t = 0, unrounded).
    """
    ph = cfg.physics
    if not 0 < ph.zeta < 1:
        raise ConfigError(f"physics.zeta = {ph.zeta}: must be in (0, 1); undamped modes never decay, so ERA cannot "
                          "separate them from noise (the paper: 0.001)")
    _positive("physics.timestep_s", ph.timestep_s)
    if ph.integrator not in INTEGRATORS:
        raise ConfigError(f"physics.integrator = {ph.integrator!r}: must be one of {', '.join(INTEGRATORS)}")
    imp = cfg.impulse
    _positive("impulse.sample_rate_hz", imp.sample_rate_hz)
    _positive("impulse.duration_s", imp.duration_s)
    if not 0 <= imp.noise_rms_fraction <= MAX_NOISE_FRACTION:
        raise ConfigError(f"impulse.noise_rms_fraction = {imp.noise_rms_fraction}: must be in [0, {MAX_NOISE_FRACTION:g}] "
                          "(0.05 is 5 % rms of each channel)")
    omega, _ = truss_mod.normal_modes(t.M, t.K)
    f_max = float(omega.max() / (2 * np.pi))
    if imp.sample_rate_hz <= 2 * f_max:
        raise ConfigError(f"impulse.sample_rate_hz = {imp.sample_rate_hz:g}: must exceed twice the highest natural "
                          f"frequency ({f_max:.1f} Hz), i.e. > {2 * f_max:.1f} Hz")
    limits.check_step(timestep_s=ph.timestep_s, omega_max_rad_s=float(omega.max()), f_max_hz=f_max)
    if omega.max() * ph.timestep_s > 1.0:
        raise ConfigError(f"physics.timestep_s = {ph.timestep_s:g}: too large for the top mode ({f_max:.1f} Hz); "
                          f"need omega_max * h <= 1, i.e. h <= {1 / omega.max():.3g} s")
    _steps_per_period(f"physics.timestep_s = {ph.timestep_s:g} with impulse.sample_rate_hz = {imp.sample_rate_hz:g}",
                      1.0 / imp.sample_rate_hz, ph.timestep_s)
    n_t = imp.duration_s * imp.sample_rate_hz
    if n_t < 200:
        raise ConfigError(f"impulse.duration_s = {imp.duration_s:g}: gives {n_t:.0f} samples; need >= 200")
    n_y, n_in = t.C_vel.shape[0], t.B_force.shape[1]
    record = IMPULSE_ARRAYS * 8 * (n_t + 1) * n_y * n_in
    budget = limits.MEMORY_FRACTION * limits.memory_bytes()
    if record > budget:
        raise ConfigError(f"impulse.duration_s = {imp.duration_s:g} at {imp.sample_rate_hz:g} Hz: the records need "
                          f"~{record / 2**30:.1f} GiB; the budget is {budget / 2**30:.1f} GiB "
                          f"({limits.MEMORY_FRACTION:.0%} of this machine's memory)")
    return n_t


def _validate_identification(cfg: Config, t: truss_mod.Truss, *, n_t: float) -> None:
    """ERA order, order sweep and Hankel size against the record and the truss; the selection's persistence."""
    imp = cfg.impulse
    n_y, n_in = t.C_vel.shape[0], t.B_force.shape[1]
    if "identify" in cfg.stages:
        _check_era_size(cfg, n_t=round(n_t) + 1, n_y=n_y, n_in=n_in)
    idc = cfg.identification
    if idc.residue_refit and not cfg.truss.fixed_nodes:
        raise ConfigError("identification.residue_refit = true with truss.fixed_nodes = [] (free-free): not supported "
                          "(the refit fits the elastic modes only, and the rigid-body response would bias them); "
                          "set it to false")
    n_modes = t.n_dof
    if idc.order and (not 2 <= idc.order or idc.order % 2):
        raise ConfigError(f"identification.order = {idc.order}: must be 0 (automatic, from the Hankel singular "
                          f"values) or an even number >= 2 (this truss has {n_modes} modes: >= {2 * n_modes} "
                          "to fit them all, over-specified by ~20 % for noisy data)")
    if idc.hankel_block_rows < 0 or idc.hankel_block_cols < 0:
        raise ConfigError("identification.hankel_block_rows/cols must be >= 0 (0: automatic)")
    lo, hi = idc.order_sweep_min, idc.order_sweep_max
    for key, v in (("order", idc.order), ("order_sweep_min", lo), ("order_sweep_max", hi)):
        if v > limits.MAX_ERA_ORDER:
            raise ConfigError(f"identification.{key} = {v}: at most {limits.MAX_ERA_ORDER} (each realization is one "
                              "eigendecomposition that no signal can interrupt: 0.4 s at order 600, 7.7 s at 2000)")
    if (lo and lo < 2) or (lo and hi and lo > hi) or idc.order_sweep_step < 2 or idc.order_sweep_step % 2:
        raise ConfigError(f"identification.order_sweep_min/max/step = {lo}/{hi}/{idc.order_sweep_step}: need "
                          "2 <= min <= max (0: automatic, order - 30 / order + 10) and an even step >= 2")
    sweep = set(range(lo or max(2, idc.order - 30), (hi or idc.order + 10) + 1, idc.order_sweep_step)) | {idc.order}
    if idc.order and len(sweep) < 2:
        raise ConfigError(f"identification.order_sweep_min/max = {lo}/{hi}: the order study needs at least two "
                          f"orders (the persistence test of moms.selection compares them)")
    rows, cols = idc.hankel_block_rows, idc.hankel_block_cols
    if "identify" in cfg.stages and (rows or cols):
        n_avail = round(n_t)  # H(1) reaches Y[rows + cols]; Y has n_avail + 1 samples
        need = rows + cols + (0 if rows and cols else 1)
        if need > n_avail:
            raise ConfigError(f"identification.hankel_block_rows/cols = {rows}/{cols}: the Hankel matrix needs "
                              f"{need + 1} samples but impulse.duration_s = {imp.duration_s:g} gives {n_avail + 1}; "
                              "use fewer blocks (0: automatic) or a longer record")
        top = max(idc.order, hi or idc.order + 10)
        for key, blocks, width in (("hankel_block_rows", rows, n_y), ("hankel_block_cols", cols, n_in)):
            if blocks and blocks * width < top:
                raise ConfigError(f"identification.{key} = {blocks}: {blocks} x {width} = {blocks * width} Hankel "
                                  f"{'rows' if width == n_y else 'columns'} cannot hold an order-{top} realization; "
                                  f"need >= {-(-top // width)} blocks (0: automatic)")
    if not 0 <= idc.persistence_min <= 1:
        raise ConfigError(f"identification.persistence_min = {idc.persistence_min}: must be in [0, 1] (the "
                          "fraction of the nearby orders of the sweep a kept mode must be found in; 0: reported, "
                          "not a test)")


def _validate_control(cfg: Config, fb_rows: dict[str, FeedbackSet]) -> None:
    """ROM sizes (Eq. 24), methods, feedback sets, weights and the rho grid."""
    idc = cfg.identification
    ctl = cfg.control
    n_u = len(cfg.truss.actuators)
    if "control" in cfg.stages and not ctl.rom_sizes:
        raise ConfigError("control.rom_sizes = []: give at least one ROM order, e.g. [24, 12]")
    for n_c in ctl.rom_sizes:
        check_rom_order("control.rom_sizes", n_c, n_u=n_u, max_order=idc.order, order_name="identification.order")
    for mth in ctl.methods:
        if mth not in ROM_METHODS:
            raise ConfigError(f"control.methods: {mth!r} is not a method; valid: {', '.join(ROM_METHODS)}")
    if ctl.msm_equation not in (27, 28):
        raise ConfigError(f"control.msm_equation = {ctl.msm_equation}: must be 27 or 28")
    for fb in ctl.feedback_sets:
        if fb not in FEEDBACK_NAMES:
            raise ConfigError(f"control.feedback_sets: {fb!r} is not valid; valid: {', '.join(FEEDBACK_NAMES)}")
        if "control" in cfg.stages and not fb_rows[fb].rows:
            raise ConfigError(f"control.feedback_sets: {fb!r} is empty for this truss (no sensor other than the "
                              "collocated ones; add truss.extra_sensors or drop it)")
    for key in ("q_weight", "r_weight", "w_intensity", "v_intensity"):
        _positive(f"control.{key}", getattr(ctl, key))
    if ctl.table1_n_c % 2 or ctl.table1_n_c < 2 * n_u or (idc.order and ctl.table1_n_c > idc.order):
        raise ConfigError(f"control.table1_n_c = {ctl.table1_n_c}: must be even, >= {2 * n_u} and <= "
                          f"identification.order = {idc.order}")
    if not 0 < ctl.rho_min < ctl.rho_max:
        raise ConfigError(f"control.rho_min/rho_max = {ctl.rho_min:g}/{ctl.rho_max:g}: need 0 < rho_min < rho_max")
    if not 2 <= ctl.n_rho <= MAX_N_RHO:
        raise ConfigError(f"control.n_rho = {ctl.n_rho}: need 2 .. {MAX_N_RHO}")


def _validate_closed_loop(cfg: Config, fb_rows: dict[str, FeedbackSet]) -> None:
    """Cases (feedback, N_C, Eq. 24), rates, start, lengths, batches, delay and the viewer."""
    idc, ph = cfg.identification, cfg.physics
    n_u = len(cfg.truss.actuators)
    cl = cfg.closed_loop
    for case in cl.cases:
        c = parse_case(case)
        if "closed_loop" not in cfg.stages:
            continue
        if not fb_rows[c.feedback].rows:
            raise ConfigError(f"closed_loop.cases: {case!r} uses feedback {c.feedback!r}, which is empty for this "
                              "truss (no sensor other than the collocated ones)")
        if c.method != Method.FULL.config_name and idc.order and c.n_c > idc.order:
            raise ConfigError(f"closed_loop.cases: {case!r}: N_C = {c.n_c} exceeds identification.order = {idc.order}")
        if c.method == Method.MOMS.config_name:
            check_rom_order(f"closed_loop.cases: {case!r}: MOMS", c.n_c, n_u=n_u, max_order=idc.order,
                            order_name="identification.order")
    _positive("closed_loop.rho", cl.rho)
    _positive("closed_loop.controller_rate_hz", cl.controller_rate_hz)
    _steps_per_period("closed_loop.controller_rate_hz", 1.0 / cl.controller_rate_hz, ph.timestep_s)
    if cl.start not in ("stationary", "rest"):
        raise ConfigError(f"closed_loop.start = {cl.start!r}: must be 'stationary' or 'rest'")
    if cl.burn_in_s < 0:
        raise ConfigError(f"closed_loop.burn_in_s = {cl.burn_in_s}: must be >= 0")
    if not 0 <= cl.duration_s <= MAX_SIMULATED_S:
        raise ConfigError(f"closed_loop.duration_s = {cl.duration_s}: must be in [0, {MAX_SIMULATED_S:g}] s "
                          "(0: automatic)")
    if cl.max_duration_s > MAX_SIMULATED_S:
        raise ConfigError(f"closed_loop.max_duration_s = {cl.max_duration_s}: must be <= {MAX_SIMULATED_S:g} s")
    if not 0 < cl.long_twin_rel_se < 1:
        raise ConfigError(f"closed_loop.long_twin_rel_se = {cl.long_twin_rel_se}: must be in (0, 1), e.g. 0.005")
    if not 0 < cl.target_rel_se < 1:
        raise ConfigError(f"closed_loop.target_rel_se = {cl.target_rel_se}: must be in (0, 1), e.g. 0.025")
    _positive("closed_loop.max_duration_s", cl.max_duration_s)
    if not 2 <= cl.n_batches <= MAX_N_BATCHES:
        raise ConfigError(f"closed_loop.n_batches = {cl.n_batches}: need 2 .. {MAX_N_BATCHES} (>= 2 for a standard "
                          "error)")
    if cl.delay_ticks not in (0, 1):
        raise ConfigError(f"closed_loop.delay_ticks = {cl.delay_ticks}: must be 0 or 1")
    if cl.delay_aware_design and cl.delay_ticks != 1:
        raise ConfigError("closed_loop.delay_aware_design = true needs closed_loop.delay_ticks = 1 (the design "
                          "predicts one tick ahead)")
    if cl.rerun not in RERUN_MODES:
        raise ConfigError(f"closed_loop.rerun = {cl.rerun!r}: must be one of {', '.join(RERUN_MODES)}")
    if cl.rerun == "spawn" and "closed_loop" in cfg.stages and not has_display():
        raise ConfigError("closed_loop.rerun = 'spawn' needs a display (DISPLAY/WAYLAND_DISPLAY unset); use "
                          "'save' and open the .rrd elsewhere, or 'serve' and a browser")


@dataclass(frozen=True)
class Case:
    """A closed-loop case: ROM method (a config name, or ``"full"``), order N_C, feedback set name."""

    method: str
    n_c: int
    feedback: str

    @property
    def name(self) -> str:
        """File-name stem of the case, ``<method>_nc<n_c>_<feedback>``."""
        return f"{self.method}_nc{self.n_c}_{self.feedback}"


def parse_case(case: str) -> Case:
    """Parse ``"<method>:<n_c>:<feedback>"`` into a ``Case``; ConfigError names what is wrong."""
    parts = case.split(":")
    if len(parts) != 3:
        raise ConfigError(f"closed-loop case {case!r}: write <method>:<n_c>:<feedback>, e.g. 'MOMS:24:collocated'")
    method, n_c_s, fb = parts
    if method not in CASE_METHODS:
        raise ConfigError(f"closed-loop case {case!r}: method {method!r} must be one of {', '.join(CASE_METHODS)}")
    try:
        n_c = int(n_c_s)
    except ValueError:
        raise ConfigError(f"closed-loop case {case!r}: N_C {n_c_s!r} must be an integer") from None
    if n_c < 2 or n_c % 2:
        raise ConfigError(f"closed-loop case {case!r}: N_C = {n_c} must be even and >= 2")
    if fb not in FEEDBACK_NAMES:
        raise ConfigError(f"closed-loop case {case!r}: feedback {fb!r} must be one of {', '.join(FEEDBACK_NAMES)}")
    return Case(method=method, n_c=n_c, feedback=fb)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def to_toml(cfg: Config) -> str:
    """The fully resolved configuration as TOML (round-trips through ``config_from_dict``)."""
    top, tables = [], []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            tables.append(f"\n[{f.name}]")
            tables += [f"{g.name} = {_toml_value(getattr(v, g.name))}" for g in dataclasses.fields(v)]
        else:
            top.append(f"{f.name} = {_toml_value(v)}")
    return "# moms-harness resolved configuration (every default written out)\n" + "\n".join(top + tables) + "\n"


def rng_for(cfg: Config, stream: str) -> np.random.Generator:
    """Independent Generator per named stream, all derived from ``cfg.seed``.

    Streams are keyed by name (not by call order), so adding a stage never
    changes the draws of another. The name enters the SeedSequence through its
    SHA-256 digest (eight 32-bit words), so every character of it counts.
    """
    digest = hashlib.sha256(stream.encode()).digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 32, 4)]
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, *words]))
