"""Under CI a skipped test fails (tests/README.md, "Skips"): the pytest side of
`awm_tests::skip_or_fail`.

The project's tests skip only for a missing dependency (robopianist, iceoryx2, music21 or tract
that does not import, a binary `cargo build` did not make, a trained bundle that is not there).
Outside CI such a test is reported as skipped, with its reason (`-ra`); where the environment
variable ``CI`` is on (set and not empty, ``0``, ``false`` or ``no``: GitHub and GitLab set
``CI=true``, and so does ``.ci/run``) the same report becomes a failure with the same reason, at
collection (a module-level ``pytest.skip`` / ``importorskip``) or in the test's setup or call
(``pytest.skip``, ``skipif``). Expected failures (``xfail``) are reported as before.

Each suite's ``tests/conftest.py`` imports the two hooks below into its namespace.
"""

import os

import pytest


def in_ci() -> bool:
    """Whether this run is CI's (the rule of `awm_tests::in_ci`)."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _reason(longrepr) -> str:
    # A skip's longrepr is (path, line, "Skipped: reason").
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        path, line, msg = longrepr
        return f"{path}:{line}: {msg}"
    return str(longrepr)


def _fail_the_skip(report) -> None:
    if report.skipped and in_ci() and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = (
            f'a skip fails under CI={os.environ["CI"]} (tests/README.md, "Skips"): '
            f"{_reason(report.longrepr)}"
        )


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector):
    report = yield
    _fail_the_skip(report)
    return report


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    report = yield
    _fail_the_skip(report)
    return report
