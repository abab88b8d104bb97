"""Text of Tables 1-2 (``harness.report.tables``): Markdown and CSV of ``moms.reduction`` rows.

Oracles: literal text (the format is the contract: the seed's 4 decimals, N/A cells,
``repr`` floats in CSV that round-trip exactly), and on the truss the row count and the
N/A cells of Table 1 against ``moms.reduction``'s rows.
"""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from harness.io.artifacts import table_to_csv
from harness.report.tables import NOT_APPLICABLE, TABLE_DIGITS, table_to_markdown
from harness.sim.truss import TrussSpec, build_truss, modal_damping_matrix, normal_modes
from moms.mass_stiffness import build_moms
from moms.reduction import Table1Row, Table2Row, table1_rows, table2_rows
from moms.types import NormalModes, SecondOrderModel

pytestmark = pytest.mark.numerics

ZETA = 1e-3

T1 = (Table1Row(1, None, None, 3, 1.0, 2, 1.0),
      Table1Row(2, 7, 0.123456789, 1, 1 / 3, 5, 2e-5),
      Table1Row(3, 12, 1e-17, 36, 0.99995, 4, 0.5))
T2 = (Table2Row("Full order", 72, 0.0499123, 0.16), Table2Row("MOMS", 24, 0.04991234567, 1e-9),
      Table2Row("Balanced Reduction", 12, 12.345678, 100.0))

T1_HEAD = ("| Second-order ROM DOF | MOMS residual mode | MOMS normalized measure | MT-MSV normal mode | "
           "MT-MSV normalized measure | MT-MSM normal mode | MT-MSM normalized measure |\n"
           "|---|---|---|---|---|---|---|\n")
T2_HEAD = ("| Model | N_c | Percent error (norm difference) | Percent error (error norm) |\n"
           "|---|---|---|---|\n")


def test_table1_markdown_text():
    assert TABLE_DIGITS == 4 and NOT_APPLICABLE == "N/A"
    assert table_to_markdown(T1) == T1_HEAD + (
        "| 1 | N/A | N/A | 3 | 1.0000 | 2 | 1.0000 |\n"
        "| 2 | 7 | 0.1235 | 1 | 0.3333 | 5 | 0.0000 |\n"
        "| 3 | 12 | 0.0000 | 36 | 1.0000 | 4 | 0.5000 |\n")
    assert table_to_markdown(T1, digits=2) == T1_HEAD + (
        "| 1 | N/A | N/A | 3 | 1.00 | 2 | 1.00 |\n"
        "| 2 | 7 | 0.12 | 1 | 0.33 | 5 | 0.00 |\n"
        "| 3 | 12 | 0.00 | 36 | 1.00 | 4 | 0.50 |\n")


def test_table2_markdown_text():
    assert table_to_markdown(T2) == T2_HEAD + (
        "| Full order | 72 | 0.0499 | 0.1600 |\n"
        "| MOMS | 24 | 0.0499 | 0.0000 |\n"
        "| Balanced Reduction | 12 | 12.3457 | 100.0000 |\n")
    assert table_to_markdown(T2, digits=2) == T2_HEAD + (
        "| Full order | 72 | 0.05 | 0.16 |\n"
        "| MOMS | 24 | 0.05 | 0.00 |\n"
        "| Balanced Reduction | 12 | 12.35 | 100.00 |\n")


def test_csv_text_and_exact_round_trip():
    assert table_to_csv(T1) == ("rom_dof,moms_residual_mode,moms_measure,msv_mode,msv_measure,msm_mode,msm_measure\n"
                                "1,,,3,1.0,2,1.0\n"
                                "2,7,0.123456789,1,0.3333333333333333,5,2e-05\n"
                                "3,12,1e-17,36,0.99995,4,0.5\n")
    assert table_to_csv(T2) == ("model,n_c,percent_norm_difference,percent_error_norm\n"
                                "Full order,72,0.0499123,0.16\n"
                                "MOMS,24,0.04991234567,1e-09\n"
                                "Balanced Reduction,12,12.345678,100.0\n")
    parsed = list(csv.DictReader(io.StringIO(table_to_csv(T1))))
    assert [float(p["msv_measure"]) for p in parsed] == [r.msv_measure for r in T1]  # repr round-trips


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="rows is empty"):
        table_to_markdown([])
    with pytest.raises(ValueError, match="rows is empty"):
        table_to_csv(())
    for bad in (-1, 2.0):
        with pytest.raises(ValueError, match="digits"):
            table_to_markdown(T2, digits=bad)


@pytest.fixture(scope="module")
def truss_tables():
    t = build_truss(TrussSpec())
    omega, phi = normal_modes(t.M, t.K)
    z = np.full(omega.size, ZETA)
    modes = NormalModes(omega_rad_s=omega, zeta=z, phi_sensors=t.C_vel @ phi, phi_inputs=t.B_force.T @ phi,
                        Xi=np.diag(2 * z * omega), collocated=np.arange(3), complexity=np.zeros(omega.size))
    D = modal_damping_matrix(t.M, phi, omega, z)
    truth = SecondOrderModel(M=t.M, D=D, K=t.K, B=t.B_force, C_vel=t.C_vel).state_space()
    msv = np.linalg.norm(modes.phi_sensors, axis=0) * np.linalg.norm(modes.phi_inputs, axis=0) / omega
    mm = build_moms(modes)
    return (table1_rows(mm, modes, msv=msv, n_c=30),
            table2_rows(modes, truth, msv=msv, moms=mm, orders=(24, 12)))


def test_truss_tables_text(truss_tables):
    t1, t2 = truss_tables
    md = table_to_markdown(t1)
    lines = md.strip().split("\n")
    assert len(lines) == 2 + 15 and lines[0].startswith("| Second-order ROM DOF")
    # the 3 physical DOF rows of MOMS are N/A (2 cells each), no other row
    assert [line.count("N/A") for line in lines[2:]] == [2] * 3 + [0] * 12
    parsed = list(csv.DictReader(io.StringIO(table_to_csv(t1))))
    assert len(parsed) == 15 and parsed[0]["moms_measure"] == "" and parsed[3]["moms_measure"] == "1.0"
    assert [float(p["msm_measure"]) for p in parsed] == [r.msm_measure for r in t1]
    md2 = table_to_markdown(t2)
    assert md2.count("\n") == 2 + 9 and "| MOMS | 24 |" in md2 and md2.startswith(T2_HEAD)
