"""Suite-wide hooks. With ``CI`` set to true (``CI=true``, as CI services and ``.ci/run`` set it), a test
that would be skipped fails instead, naming what is missing: on CI a missing ``../shared`` data folder,
a missing dev dependency or a missing Chromium is a broken setup, not a pass.

Locally (``CI`` unset) skips stay skips, so the suite runs on a machine without the shared data.
Tests marked ``gpu`` (they need a CUDA device) skip with their reason even with ``CI=true``.
"""

from __future__ import annotations

import os

import pytest

_TRUE = ("1", "true", "yes", "on")


def ci_strict() -> bool:
    """Whether skips count as failures (the ``CI`` environment variable is true)."""
    return os.environ.get("CI", "").strip().lower() in _TRUE


def _skip_reason(report: pytest.TestReport | pytest.CollectReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        reason = str(longrepr[2])
        return reason.removeprefix("Skipped: ")
    return str(longrepr)


def _fail_instead(report: pytest.TestReport | pytest.CollectReport) -> None:
    reason = _skip_reason(report)
    report.outcome = "failed"
    report.longrepr = (f"CI=true and this test would be skipped: {reason}. Provide what is missing (the "
                       "../shared data folder, `pip install -e .[dev]`, or the apt packages of .ci/run), or "
                       "unset CI to allow skips.")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):  # noqa: ARG001
    outcome = yield
    report = outcome.get_result()
    # a test marked gpu needs hardware a CI machine may lack: its skip stays a skip
    if (ci_strict() and report.skipped and not hasattr(report, "wasxfail")
            and item.get_closest_marker("gpu") is None):
        _fail_instead(report)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector):  # noqa: ARG001
    outcome = yield
    report = outcome.get_result()
    if ci_strict() and report.skipped:
        _fail_instead(report)
