"""The runnable examples (``>>>``) of the docstrings, run as doctests; every public module's ``__all__``.

Every package's overview docstring must hold one; any other module of the package that has examples has
them run too. Doctests run under the suite's own warning filters (warnings are errors).
"""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import io
import pkgutil
from pathlib import Path

import pytest

import wamival

#: The packages whose overview docstring must carry a runnable example.
PACKAGES = (
    "wamival",
    "wamival.scene",
    "wamival.detect",
    "wamival.track",
    "wamival.dnntest",
    "wamival.validate",
    "wamival.campaign",
    "wamival.report",
)


def _modules_with_examples() -> list[str]:
    """Modules of the package whose source holds a ``>>>`` (read as text: only those are imported)."""
    names = []
    for info in pkgutil.walk_packages(wamival.__path__, "wamival."):
        spec = importlib.util.find_spec(info.name)
        if spec is not None and spec.origin and spec.origin.endswith(".py"):
            if ">>>" in Path(spec.origin).read_text(encoding="utf-8"):
                names.append(info.name)
    return names


@pytest.mark.parametrize("name", PACKAGES)
def test_package_overview_has_an_example(name: str) -> None:
    doc = importlib.import_module(name).__doc__ or ""
    assert ">>>" in doc, f"{name}'s overview docstring has no runnable example (>>>)"


@pytest.mark.parametrize("name", sorted(set(PACKAGES) | set(_modules_with_examples())))
def test_examples_run(name: str) -> None:
    module = importlib.import_module(name)
    flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    runner = doctest.DocTestRunner(optionflags=flags)
    out = io.StringIO()
    tests = [t for t in doctest.DocTestFinder().find(module, name) if t.examples]
    for test in tests:
        runner.run(test, out=out.write)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0 or name not in PACKAGES, f"{name}: no examples ran"
    assert result.failed == 0, out.getvalue()


def _public_modules() -> list[str]:
    return [
        info.name
        for info in pkgutil.walk_packages(wamival.__path__, "wamival.")
        if not info.ispkg and not info.name.rsplit(".", 1)[-1].startswith("_")
    ]


@pytest.mark.parametrize("name", _public_modules())
def test_public_module_declares_its_names(name: str) -> None:
    module = importlib.import_module(name)
    names = getattr(module, "__all__", None)
    assert names is not None, f"{name} has no __all__"
    assert [n for n in names if not hasattr(module, n)] == [], f"{name}.__all__ names what it lacks"
    assert len(set(names)) == len(names), f"{name}.__all__ repeats a name"
