"""Architecture rules that the code must keep."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("mujoco", "mcap", "mcap_protobuf", "rerun", "harness")
#: Public functions not re-exported by ``moms/__init__.py``: their names are their modules'.
NOT_REEXPORTED = {"moms.era.era", "moms.cbsi.cbsi"}


def test_moms_never_imports_mujoco_mcap_rerun_or_harness_statically():
    for path in sorted((ROOT / "moms").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for n in names:
                assert n.split(".")[0] not in FORBIDDEN, f"{path.name} imports {n}"


def test_importing_all_of_moms_loads_none_of_them():
    mods = [f"moms.{p.stem}" for p in (ROOT / "moms").glob("*.py") if p.stem != "__init__"]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in mods)
            + f"bad = [m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}]\nprint(bad)\n"
            "sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def test_no_global_numpy_rng_anywhere():
    for pkg in ("moms", "harness"):
        for path in (ROOT / pkg).glob("*.py"):
            text = path.read_text()
            for bad in ("np.random.seed(", "np.random.rand(", "np.random.randn(", "np.random.normal(",
                        "np.random.uniform(", "np.random.random("):
                assert bad not in text, f"{path.name} uses the global RNG ({bad})"


def test_every_public_moms_function_and_class_has_a_docstring():
    import importlib
    import inspect

    missing = []
    for path in sorted((ROOT / "moms").glob("*.py")):
        mod = importlib.import_module(f"moms.{path.stem}")
        if not (mod.__doc__ or "").strip():
            missing.append(f"moms.{path.stem}")
        for name, obj in vars(mod).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != mod.__name__:
                continue
            if (inspect.isfunction(obj) or inspect.isclass(obj)) and not (obj.__doc__ or "").strip():
                missing.append(f"moms.{path.stem}.{name}")
    assert not missing, f"no docstring: {missing}"


def test_moms_all_names_the_public_api():
    """``moms.__all__``: the submodules and every public class and function defined in them."""
    import importlib
    import inspect

    import moms

    assert len(set(moms.__all__)) == len(moms.__all__)
    assert all(hasattr(moms, n) for n in moms.__all__)
    want = set()
    for path in sorted((ROOT / "moms").glob("*.py")):
        if path.stem == "__init__":
            continue
        mod = importlib.import_module(f"moms.{path.stem}")
        want.add(path.stem)
        assert getattr(moms, path.stem) is mod  # ``moms.era`` etc. stay the modules
        for name, obj in vars(mod).items():
            if (not name.startswith("_") and getattr(obj, "__module__", None) == mod.__name__
                    and (inspect.isfunction(obj) or inspect.isclass(obj))
                    and f"{mod.__name__}.{name}" not in NOT_REEXPORTED):
                want.add(name)
                assert getattr(moms, name) is obj, name
    assert set(moms.__all__) == want
