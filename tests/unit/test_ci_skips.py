"""With CI=true a skip is a failure naming what is missing (the hooks of ``tests/conftest.py``).

Each case runs pytest in a fresh directory holding a copy of the suite's conftest and a small test
module, in a subprocess with ``CI`` set or unset.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

CONFTEST = Path(__file__).resolve().parents[1] / "conftest.py"

MODULES = {
    "test_data.py": """
        import pytest
        def test_needs_shared():
            pytest.skip("shared data folder ../shared/data is absent")
        def test_plain():
            pass
        @pytest.mark.xfail(reason="a known defect", strict=True)
        def test_known():
            assert False
    """,
    "test_gpu.py": """
        import pytest
        @pytest.mark.gpu
        def test_on_the_gpu():
            pytest.skip("no CUDA device here")
        def test_not_marked():
            pytest.skip("no CUDA device here")
    """,
    "test_dependency.py": """
        import pytest
        pytest.importorskip("no_such_dev_dep_xyz", reason="no_such_dev_dep_xyz is a dev dependency")
        def test_uses_it():
            pass
    """,
}


def _run(tmp_path: Path, module: str, ci: str | None) -> subprocess.CompletedProcess[str]:
    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / module).write_text(textwrap.dedent(MODULES[module]))
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", module],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("ci", ["true", "1"])
def test_a_skip_for_missing_data_fails_under_ci(tmp_path: Path, ci: str) -> None:
    out = _run(tmp_path, "test_data.py", ci)
    assert out.returncode == 1, out.stdout
    assert "FAILED test_data.py::test_needs_shared" in out.stdout
    assert "shared data folder ../shared/data is absent" in out.stdout
    assert "1 failed, 1 passed, 1 xfailed" in out.stdout  # an expected failure stays one


def test_a_missing_dev_dependency_fails_under_ci(tmp_path: Path) -> None:
    out = _run(tmp_path, "test_dependency.py", "true")
    assert out.returncode != 0
    assert "no_such_dev_dep_xyz is a dev dependency" in out.stdout


@pytest.mark.parametrize("ci", [None, "false"])
def test_skips_stay_skips_off_ci(tmp_path: Path, ci: str | None) -> None:
    out = _run(tmp_path, "test_data.py", ci)
    assert out.returncode == 0, out.stdout
    assert "1 passed, 1 skipped, 1 xfailed" in out.stdout
    dep = _run(tmp_path, "test_dependency.py", ci)
    assert dep.returncode == pytest.ExitCode.NO_TESTS_COLLECTED and "1 skipped" in dep.stdout, dep.stdout


def test_a_gpu_test_skips_under_ci_but_only_when_marked(tmp_path: Path) -> None:
    out = _run(tmp_path, "test_gpu.py", "true")
    assert "FAILED test_gpu.py::test_not_marked" in out.stdout, out.stdout
    assert "FAILED test_gpu.py::test_on_the_gpu" not in out.stdout
    assert "1 failed, 1 skipped" in out.stdout, out.stdout
