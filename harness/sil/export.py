"""The exported controller: the discrete controller the closed-loop stage runs, as a JSON document.

Format ``moms-harness-controller`` version 1 (every number a JSON number written by Python's
``repr``, 17 significant digits, so it reads back bit for bit with any correctly rounded
``strtod``)::

    x[k+1] = A x[k] + B z[k],   u[k] = C x[k] + D z[k]

at ``period_s``; z[k] (m/s, the ``sensors`` in order) is measured at t_k = k period_s; u[k] (N, the
``actuators`` in order) is held over [t_k, t_k + period_s) with ``delay_ticks = 0``, or over
[t_{k+1}, t_{k+2}) with a one-tick computational delay (the plant server applies it: the controller
itself is the same). Matrices are lists of rows: ``A`` (n_x, n_x), ``B`` (n_x, n_z), ``C`` (n_u, n_x),
``D`` (n_u, n_z); they come last in the document, after every scalar and name. ``noise`` gives the
intensities the design assumed (W at the actuators, V at the sensors, continuous, and per tick:
intensity / period_s). ``designed_for_delay_ticks`` is 1 for the delay-aware design
(``moms.delay.delay_aware_design``), which must run with the delay.
"""

from __future__ import annotations

import json

import numpy as np

from harness.io.rundir import versions
from harness.sil.protocol import PROTOCOL_VERSION
from harness.stages.closed_loop import CasePlan
from harness.stages.plant import PlantResult

FORMAT_NAME = "moms-harness-controller"
FORMAT_VERSION = 1
#: Keys of the matrices, written last (``examples/sil_client.c`` reads them by key).
MATRIX_KEYS = ("A", "B", "C", "D")


def case_text(plan: CasePlan) -> str:
    """``METHOD:N_C:FEEDBACK`` of a planned case.

    Parameters
    ----------
    plan : the planned case.
    """
    c = plan.case
    return f"{c.method}:{c.n_c}:{c.feedback}"


def controller_document(plan: CasePlan, plant: PlantResult, *, seed: int, delay_aware: bool) -> dict[str, object]:
    """The exported controller of a planned case (module docstring).

    Parameters
    ----------
    plan : the planned case; ``plan.design.controller`` is exported (without the loop's delay).
    plant : sensor and actuator names.
    seed : the run's seed (provenance).
    delay_aware : the design is ``moms.delay.delay_aware_design``'s (it must run with a one-tick delay).

    Returns
    -------
    dict : JSON-able, matrices as lists of rows, the keys of ``MATRIX_KEYS`` last.
    """
    k = plan.design.controller
    w = plan.design.continuous.weights
    truss = plant.truss
    n_x, n_z, n_u = k.a.shape[0], k.b.shape[1], k.c.shape[0]
    doc: dict[str, object] = {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "protocol_version": PROTOCOL_VERSION,
        "case": case_text(plan), "case_name": plan.case.name, "method": plan.method_label, "rom_states": plan.n_c,
        "rho": plan.rho, "period_s": plan.period_s, "rate_hz": 1.0 / plan.period_s,
        "designed_for_delay_ticks": 1 if delay_aware else 0,
        "equations": "x[k+1] = A x[k] + B z[k]; u[k] = C x[k] + D z[k]",
        "n_x": n_x, "n_z": n_z, "n_u": n_u,
        "sensors": [truss.sensor_names[i] for i in plan.feedback_rows], "actuators": list(truss.actuator_names),
        "units": {"z": "m/s", "u": "N", "x": "controller state (the ROM's own coordinates)"},
        "noise": {"w_intensity_N2_s": w.w_intensity, "v_intensity_m2_per_s": w.v_intensity,
                  "w_variance_per_tick_N2": w.w_intensity / plan.period_s,
                  "v_variance_per_tick_m2_per_s2": w.v_intensity / plan.period_s},
        "seed": seed, "versions": versions(),
    }
    for key, m in zip(MATRIX_KEYS, (k.a, k.b, k.c, k.d)):
        doc[key] = np.asarray(m, dtype=float).tolist()
    return doc


def dumps(doc: dict[str, object]) -> str:
    """The document as JSON text (floats by ``repr``: exact round trip).

    Parameters
    ----------
    doc : from ``controller_document``.
    """
    return json.dumps(doc, indent=1) + "\n"
