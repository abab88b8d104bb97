"""Build the compiled parts: the native modal-damping callback ``harness.sim._damping`` and the SIL
server's per-tick wire work ``harness.sil._wire``.

Everything else is in ``pyproject.toml``; this file exists because the MuJoCo include
directory must be found at build time. The C file uses MuJoCo's struct layout, so it
must be compiled against the headers of the MuJoCo that will run it (the loader in
``harness.sim.plant`` checks ``mjVERSION_HEADER`` against ``mujoco.mj_version()``).
Search order:

1. the environment being installed into (``sysconfig`` paths): under pip's build
   isolation that is still the interpreter's own site-packages, i.e. the MuJoCo the
   package will import at run time;
2. the build environment (``mujoco-core`` in ``[build-system] requires``), for a fresh
   environment where MuJoCo is installed only after the build, as the same newest
   release pip then installs.
"""

from __future__ import annotations

import importlib.util
import sys
import sysconfig
from pathlib import Path

from setuptools import Extension, setup


def mujoco_include_dir() -> str:
    """The ``include`` directory of the MuJoCo package (it holds ``mujoco/mujoco.h``)."""
    paths = sysconfig.get_paths()
    candidates = [Path(paths[k]) / "mujoco" for k in ("platlib", "purelib")]
    spec = importlib.util.find_spec("mujoco")
    if spec is not None and spec.submodule_search_locations:
        candidates += [Path(p) for p in spec.submodule_search_locations]
    for package in candidates:
        include = package / "include"
        if (include / "mujoco" / "mujoco.h").is_file():
            return str(include)
    raise RuntimeError("MuJoCo headers (mujoco/include/mujoco/mujoco.h) not found in "
                       f"{[str(c) for c in candidates]}; install mujoco first")


# no fused multiply-add but the explicit fma() calls: OpenBLAS's summation order on every
# machine (see harness/sim/_damping.c); libm for fma() where the CPU has no FMA instruction
UNIX = sys.platform != "win32"
# harness.sil._wire: the SIL server's per-tick wire work (sockets: POSIX only)
setup(ext_modules=[Extension("harness.sim._damping", ["harness/sim/_damping.c"],
                             include_dirs=[mujoco_include_dir()],
                             extra_compile_args=["-ffp-contract=off"] if UNIX else [],
                             libraries=["m"] if UNIX else []),
                   *([Extension("harness.sil._wire", ["harness/sil/_wire.c"])] if UNIX else [])])
