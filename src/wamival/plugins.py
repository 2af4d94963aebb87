"""A user's code named as ``module:function`` (``--model``, ``--models``, ``--architecture``).

The module is imported from ``PYTHONPATH`` (and the current directory); the function is called by the
caller. Nothing is imported until :func:`load_function` is called.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = ["is_function_spec", "load_function"]


def is_function_spec(text: str | os.PathLike[str]) -> bool:
    """Whether ``text`` names ``module:function`` (dotted module, identifier) rather than a path."""
    if not isinstance(text, str) or text.count(":") != 1 or Path(text).exists():
        return False
    module, function = text.split(":")
    return all(part.isidentifier() for part in module.split(".")) and function.isidentifier()


def load_function(spec: str, *, option: str) -> Callable[..., object]:
    """The function named by ``spec`` (``module:function``); ``option`` names the option or key for the
    error messages.

    Raises
    ------
    ValueError
        When ``spec`` is not of that form, the module cannot be imported or has no such function.
    """
    if not is_function_spec(spec):
        raise ValueError(f"{option} must be module:function (e.g. mynets:make_pair), got {spec!r}")
    mod_name, fn_name = spec.split(":")
    if "" not in sys.path:
        sys.path.insert(0, "")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(
            f"{option} {spec}: cannot import {mod_name!r} ({exc}); put it on PYTHONPATH"
        ) from None
    fn = getattr(module, fn_name, None)
    if not callable(fn):
        raise ValueError(f"{option} {spec}: {mod_name} has no function {fn_name!r}")
    return fn
