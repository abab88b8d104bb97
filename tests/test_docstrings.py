"""Every public function and method documents exactly its parameters (numpydoc ``Parameters``).

Modelled on python-control's ``control/tests/docstrings_test.py``, but parsing with
``numpydoc.docscrape`` instead of regular expressions, and failing instead of warning:

* every parameter of the signature (except ``self`` / ``cls``) has an entry in the
  ``Parameters`` (or ``Other Parameters``) section; an entry ``a, b : ...`` documents
  both ``a`` and ``b``, ``*args`` / ``**kwargs`` document the variadic parameters;
* no entry names a parameter the signature does not have;
* numpydoc parses the docstring without a warning (unknown sections, bad layout).

Checked: every module of the ``moms`` package, and every module named in
``EXTRA_MODULES`` (add a dotted module name there to check it too). Public means a
name without a leading underscore, defined in that module (re-exports are checked
where they are defined); methods are the public functions, static methods and
class methods in a public class's own ``__dict__`` (properties take no parameters).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import warnings

import pytest
from numpydoc.docscrape import NumpyDocString

import moms

#: Modules outside ``moms`` whose docstrings are held to the same rule.
EXTRA_MODULES: tuple[str, ...] = (
    "harness.report.tables", "harness.stages.plant", "harness.stages.impulse", "harness.stages.identify",
    "harness.stages.control", "harness.stages.closed_loop", "harness.stages.closed_loop_plan",
    "harness.stages.closed_loop_pair", "harness.stages.closed_loop_rows", "harness.cancel", "harness.io.codec",
    "harness.io.artifacts", "harness.io.stage_recordings", "harness.run", "harness.sim.impulse", "harness.sim.timing", "harness.stages.verdicts",
    "harness.sim.faults", "harness.sim.long_twin", "harness.report.readme", "harness.sil.protocol",
    "harness.sil.server", "harness.sil.export", "harness.sil.run", "harness.sil.merge")

MOMS_MODULES = tuple(sorted(f"moms.{m.name}" for m in pkgutil.iter_modules(moms.__path__)))
PARAMETER_SECTIONS = ("Parameters", "Other Parameters")


def public_callables(module):
    """(qualified name, function) of the public functions and methods defined in ``module``."""
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield f"{module.__name__}.{name}", obj
        elif inspect.isclass(obj):
            for attr, member in vars(obj).items():
                if attr.startswith("_"):
                    continue
                if isinstance(member, (staticmethod, classmethod)):
                    member = member.__func__
                if inspect.isfunction(member):
                    yield f"{module.__name__}.{name}.{attr}", member


def signature_names(func) -> set[str]:
    params = list(inspect.signature(func).parameters.values())
    is_method = "." in func.__qualname__.replace(".<locals>.", ":")  # a module-level f(cls, ...) keeps its cls
    if params and params[0].name in ("self", "cls") and is_method:
        params = params[1:]
    return {p.name for p in params}


def documented_names(doc: NumpyDocString) -> list[str]:
    names = []
    for section in PARAMETER_SECTIONS:
        for entry in doc[section]:
            names += [n.strip().lstrip("*") for n in entry.name.split(",") if n.strip()]
    return names


def docstring_problems(qualname: str, func) -> list[str]:
    text = inspect.getdoc(func)
    if not text:
        return [f"{qualname}: no docstring"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            doc = NumpyDocString(text)
        except Exception as exc:  # numpydoc raises ValueError/ParseError subclasses on bad layout
            return [f"{qualname}: numpydoc cannot parse the docstring ({type(exc).__name__}: {exc})"]
    problems = [f"{qualname}: numpydoc: {w.message}" for w in caught]
    sig = signature_names(func)
    documented = documented_names(doc)
    missing = sorted(sig - set(documented))
    extra = sorted(set(documented) - sig)
    twice = sorted({n for n in documented if documented.count(n) > 1})
    if missing:
        problems.append(f"{qualname}: parameters not in the Parameters section: {missing}")
    if extra:
        problems.append(f"{qualname}: Parameters entries that are not parameters: {extra}")
    if twice:
        problems.append(f"{qualname}: parameters documented twice: {twice}")
    return problems


@pytest.mark.parametrize("module_name", MOMS_MODULES + EXTRA_MODULES)
def test_parameters_sections_match_signatures(module_name):
    module = importlib.import_module(module_name)
    checked = list(public_callables(module))
    problems = [p for qualname, func in checked for p in docstring_problems(qualname, func)]
    assert not problems, "\n".join(problems)


def test_the_checker_catches_mistakes():
    """The rule itself, on functions written to break it."""

    def good(a, b, *, c=1, **kwargs):
        """Doc.

        Parameters
        ----------
        a, b : float
            Two.
        c : int
            One.
        **kwargs
            Rest.
        """

    def bad(a, b):
        """Doc.

        Parameters
        ----------
        a : float
            One.
        z : float
            Not a parameter.
        """

    def squashed(a, b):
        """Doc.

        Parameters
        ----------
        a : (n,) array, m; b : (n,) array, s.
        """

    assert docstring_problems("good", good) == []
    assert docstring_problems("bad", bad) == ["bad: parameters not in the Parameters section: ['b']",
                                              "bad: Parameters entries that are not parameters: ['z']"]
    assert docstring_problems("squashed", squashed) == ["squashed: parameters not in the Parameters section: ['b']"]
    assert MOMS_MODULES and "moms.lqg" in MOMS_MODULES and "moms.scoring" in MOMS_MODULES
