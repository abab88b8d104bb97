"""Pure numerics of the seed paper: identification, MOMS reduced-order models and LQG control.

From measured pulse responses to a reduced-order LQG controller, in the order of the
seed paper ("Consistent Model Reduction of Experimental Modal Parameters for
Reduced-Order Control"):

========================  ==============================================================
``moms.discretize``        ZOH discretization and Markov parameters (the pulse convention)
``moms.era``              ERA: Markov parameters -> ``Realization`` (Sec. II, Eq. 1)
``moms.cbsi``             CBSI: realization -> mass-normalized ``NormalModes`` (Sec. II)
``moms.selection``        which identified modes are physical (persistence, EMAC, MPC, complexity)
``moms.refit``            poles and residues refit to the whole record (least squares)
``moms.rigid``            rigid-body modes of a free-free structure from the ERA pole cluster at s = 0
``moms.mass_stiffness``   ``NormalModes`` -> ``MomsModel`` (Eqs. 13-20, 15); Guyan Kbar (Eq. 7)
``moms.ranking``          effective interface mass (Eq. 23), MSV, mode shape magnitude (Eqs. 26-28)
``moms.reduction``        ROMs (MOMS, modal truncation, balanced), Eq. 29, Tables 1-2 rows
``moms.methods``          ``Method``: one name per reduction method (config name and display label)
``moms.frequency_response`` frequency response of a state-space model (figures)
``moms.lqg``              LQG design and closed-loop covariances (Eqs. 30-40), sampled data
``moms.delay``            a one-tick computational delay: the delayed controller, the delay-aware LQG
``moms.statistics``       standard error of simulated covariance estimates
``moms.verdicts``         verdicts of checks: p-values, Holm over a family, power, amplitude-scaling fit
``moms.scoring``          identified modes against a known truth (simulated data only)
``moms.types``            ``StateSpace``, ``SecondOrderModel``, ``NormalModes``; axis conventions
========================  ==============================================================

Only numpy, scipy and python-control are used: ``moms`` never imports MuJoCo, MCAP,
Rerun or ``harness``. The public classes and functions of the submodules are
re-exported here, except ``moms.era.era`` and ``moms.cbsi.cbsi``, whose names are
those of their modules (``moms.era`` and ``moms.cbsi`` stay the modules); constants
are reached through their modules.
"""

from moms import (cbsi, delay, discretize, era, frequency_response, lqg, mass_stiffness, methods, ranking, reduction,
                  refit, rigid, scoring, selection, statistics, types, verdicts)
from moms.cbsi import CbsiResult, DroppedMode, complexity, normalize_modes
from moms.delay import delay_aware_design, delayed_controller, with_delay
from moms.discretize import checked_markov, discretize_zoh, markov_parameters
from moms.era import (
    HankelFactorization, ModeTable, Realization, RejectedPole, StabilizationDiagram, auto_order, block_hankel,
    continuous_subset, era_orders, factor_hankel, hankel_size, realize, signal_order, stabilization_diagram,
)
from moms.frequency_response import freq_response
from moms.lqg import (
    ClosedLoopCovariance, FeedbackSet, LqgDesign, LqgWeights, SampledLoopCovariance, SampledLqgDesign, SweepRow,
    assemble_closed_loop, assemble_sampled_loop, design_lqg, design_sampled_lqg, evaluate_closed_loop,
    evaluate_sampled_loop, feedback_sets, remove_rigid_displacements, sampled_cost, sweep_rho, to_modal_coordinates,
)
from moms.mass_stiffness import MomsModel, build_moms, constraint_coordinates, guyan_stiffness, kbar_from_shapes
from moms.methods import Method
from moms.ranking import Ranking, effective_interface_mass, mode_shape_magnitude, msv_ranking, rank_by
from moms.reduction import (
    ReducedModel, StaticCompleteness, Table1Row, Table2Row, balanced_rom, build_rom, elastic_part, full_order_model,
    modal_truncation, moms_rom, msm_ranking, mt_msm_rom, mt_msv_rom, normal_mode_state_space, rigid_first, rigid_mask,
    static_completeness, static_receptance, table1_rows, table2_rows,
)
from moms.refit import ResidueFit, design_matrix, modal_state_space, pole_powers, refit_realization, refit_residues
from moms.rigid import (RigidCluster, RigidModes, merge_modes, planar_rigid_shapes, rigid_cluster, rigid_modes,
                        unreached_rigid_motion)
from moms.scoring import FrequencyMatch, ModeMatch, found_truth_modes, match_frequencies, match_modes, modal_energy_share
from moms.selection import ModeSelection, SelectionCriteria, persistence, select_modes
from moms.statistics import (PairedBatchMeans, TraceEstimatorVariance, paired_batch_means, stationary_draw,
                             trace_estimator_variance)
from moms.types import NormalModes, SecondOrderModel, StateSpace
from moms.verdicts import (ScalingFit, critical_value, detectable_error, fit_amplitude_scaling, holm_reject,
                           two_sided_p)

__all__ = [
    # submodules
    "cbsi", "delay", "discretize", "era", "frequency_response", "lqg", "mass_stiffness", "methods", "ranking", "reduction",
    "refit", "rigid", "scoring", "selection", "statistics", "types", "verdicts",
    # moms.delay
    "delay_aware_design", "delayed_controller", "with_delay",
    # moms.types
    "NormalModes", "SecondOrderModel", "StateSpace",
    # moms.discretize
    "checked_markov", "discretize_zoh", "markov_parameters",
    # moms.era (the function ``era`` is ``moms.era.era``)
    "HankelFactorization", "ModeTable", "Realization", "RejectedPole", "StabilizationDiagram", "auto_order",
    "block_hankel", "continuous_subset", "era_orders", "factor_hankel", "hankel_size", "realize", "signal_order",
    "stabilization_diagram",
    # moms.cbsi (the function ``cbsi`` is ``moms.cbsi.cbsi``)
    "CbsiResult", "DroppedMode", "complexity", "normalize_modes",
    # moms.mass_stiffness
    "MomsModel", "build_moms", "constraint_coordinates", "guyan_stiffness", "kbar_from_shapes",
    # moms.ranking
    "Ranking", "effective_interface_mass", "mode_shape_magnitude", "msv_ranking", "rank_by",
    # moms.methods
    "Method",
    # moms.frequency_response
    "freq_response",
    # moms.reduction
    "ReducedModel", "StaticCompleteness", "Table1Row", "Table2Row", "balanced_rom", "build_rom", "elastic_part",
    "full_order_model", "modal_truncation", "moms_rom", "msm_ranking", "mt_msm_rom", "mt_msv_rom",
    "normal_mode_state_space", "rigid_first", "rigid_mask", "static_completeness", "static_receptance", "table1_rows",
    "table2_rows",
    # moms.lqg
    "ClosedLoopCovariance", "FeedbackSet", "LqgDesign", "LqgWeights", "SampledLoopCovariance", "SampledLqgDesign",
    "SweepRow", "assemble_closed_loop", "assemble_sampled_loop", "design_lqg", "design_sampled_lqg",
    "evaluate_closed_loop", "evaluate_sampled_loop", "feedback_sets", "remove_rigid_displacements", "sampled_cost",
    "sweep_rho",
    "to_modal_coordinates",
    # moms.statistics
    "PairedBatchMeans", "TraceEstimatorVariance", "paired_batch_means", "stationary_draw", "trace_estimator_variance",
    # moms.scoring
    "FrequencyMatch", "ModeMatch", "found_truth_modes", "match_frequencies", "match_modes", "modal_energy_share",
    # moms.selection
    "ModeSelection", "SelectionCriteria", "persistence", "select_modes",
    # moms.refit
    "ResidueFit", "design_matrix", "modal_state_space", "pole_powers", "refit_realization", "refit_residues",
    # moms.rigid
    "RigidCluster", "RigidModes", "merge_modes", "planar_rigid_shapes", "rigid_cluster", "rigid_modes",
    "unreached_rigid_motion",
    # moms.verdicts
    "ScalingFit", "critical_value", "detectable_error", "fit_amplitude_scaling", "holm_reject", "two_sided_p",
]
