import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# Under CI=true a skipped test (a missing dependency) fails: tests/README.md, "Skips".
sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tests" / "python"))
from ci_skips import pytest_make_collect_report, pytest_runtest_makereport  # noqa: E402,F401
