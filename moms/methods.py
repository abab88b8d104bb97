"""The reduction methods: one name per method, its configuration name and its display label.

A method is named once here. The configuration (``control.methods``, closed-loop cases) uses
``Method.config_name`` ("BR"); results, tables and figures use ``Method.label`` ("Balanced
Reduction", the seed paper's Table 2 wording). Code compares methods through this enum, never
by matching label strings.

References
----------
The seed paper, Table 2 (method labels), Secs. IV-V.B.
"""

from __future__ import annotations

import enum


class Method(enum.Enum):
    """A reduced-order-model method (or the full identified model): ``(config_name, label)``."""

    MOMS = ("MOMS", "MOMS")
    MT_MSV = ("MT-MSV", "MT-MSV")
    MT_MSM = ("MT-MSM", "MT-MSM")
    BR = ("BR", "Balanced Reduction")
    FULL = ("full", "Full order")

    @property
    def config_name(self) -> str:
        """The name in a configuration file (``control.methods``, ``closed_loop.cases``)."""
        return self.value[0]

    @property
    def label(self) -> str:
        """The name in results (``ReducedModel.method``, sweep rows), tables and figures."""
        return self.value[1]

    @classmethod
    def from_config(cls, name: str) -> Method:
        """The method of a configuration name.

        Parameters
        ----------
        name : one of ``CONFIG_NAMES``.

        Raises
        ------
        ValueError : ``name`` is not a method's configuration name.
        """
        for m in cls:
            if m.config_name == name:
                return m
        raise ValueError(f"method = {name!r}: must be one of {CONFIG_NAMES}")

    def msm_label(self, equation: int) -> str:
        """The label of MT-MSM ordered by a named equation, e.g. ``"MT-MSM (Eq. 27)"``.

        Parameters
        ----------
        equation : 27 or 28, the mode-shape-magnitude measure (Eqs. 27-28).
        """
        if self is not Method.MT_MSM:
            raise ValueError(f"msm_label: {self.config_name!r} is not MT-MSM")
        return f"{self.label} (Eq. {equation})"


#: The ROM methods of the configuration, in the default ``control.methods`` order.
ROM_METHODS = (Method.MOMS, Method.MT_MSV, Method.MT_MSM, Method.BR)
#: Their configuration names; ``moms.reduction.build_rom`` also accepts ``Method.FULL.config_name``.
CONFIG_NAMES = tuple(m.config_name for m in ROM_METHODS) + (Method.FULL.config_name,)
