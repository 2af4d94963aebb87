"""The CLI asks OpenMP for sleeping (PASSIVE) waits unless the user chose a policy."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from wamival import cli


def test_the_cli_sets_a_passive_wait_policy_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert cli.main([]) == 2  # no command: the help
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"


def test_a_policy_the_user_exported_wins(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    cli.main([])
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"


def test_it_is_set_before_torch_loads_its_openmp_runtime() -> None:
    """OpenMP reads the variable once, when it loads: a command must not import torch before main."""
    code = "import sys; import wamival.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.stdout.strip() == "False"
