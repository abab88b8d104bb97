"""Rigid-body modes of a free-free structure from an ERA realization of velocity pulse responses.

For a force input and a velocity output a rigid-body mode (eta'' = phi_u^T u,
y = phi_y eta') is one state, eta', with A_c = 0: its transfer function is
phi_y phi_u^T / s, a pole at s = 0 with residue phi_y phi_u^T. In the ZOH pulse
convention of ``moms.sampling`` its discrete pole is z = 1 and its pulse response is
the constant phi_y phi_u^T dt per unit-sample force (the displacement eta is not seen
by a velocity sensor, so ERA's minimal realization has no state for it).

With n_r rigid-body modes ERA returns a near-degenerate cluster of n_r poles near
z = 1 (real, or pairs at ~0 Hz, possibly |z| slightly > 1 from noise); the poles and
eigenvectors inside the cluster are not individually determined, but the cluster's
summed residue is.
"""

from __future__ import annotations

#: Poles below this natural frequency, Hz, are treated as rigid-body modes (here) and
#: not as elastic modes (``moms.selection``). A pole that completes less than one cycle
#: over the longest window ERA can use (the whole record: 10 s at the default
#: ``impulse.duration_s``, frequency resolution 1 / 10 s = 0.1 Hz; the default Hankel
#: window spans 4.4 s, 0.23 Hz) cannot be told from a rigid-body pole. The lowest
#: elastic mode of any configured truss is far above (cantilever 2.48 Hz, free-free
#: 13.0 Hz for the default 9-bay geometry).
RIGID_MAX_HZ = 0.1
