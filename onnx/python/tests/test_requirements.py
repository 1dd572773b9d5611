"""The lock file that scripts/setup-python installs (with --no-deps) must hold every direct pin
of requirements.txt at the same version, and the installed environment must match the lock."""

from __future__ import annotations

import re
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _pins(path: Path) -> dict[str, str]:
    pins = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)", line)
        assert m, f"{path.name}:{n}: not a plain 'name==version' pin: {line!r}"
        pins[re.sub(r"[-_.]+", "-", m.group(1)).lower()] = m.group(2)
    return pins


def test_lock_holds_every_direct_requirement_at_its_version():
    direct = _pins(HERE / "requirements.txt")
    lock = _pins(HERE / "requirements.lock")
    missing = {k: v for k, v in direct.items() if k not in lock}
    assert not missing, f"requirements.lock lacks {missing}"
    differ = {k: (v, lock[k]) for k, v in direct.items() if lock[k] != v}
    assert not differ, f"requirements.txt vs requirements.lock versions differ: {differ}"
    assert "triton" not in lock, "triton is left out on purpose (1 GB, unused)"


def test_installed_environment_matches_the_lock():
    lock = _pins(HERE / "requirements.lock")
    wrong = {}
    for name, version in lock.items():
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            have = None
        if have != version:
            wrong[name] = (version, have)
    assert not wrong, f"installed vs requirements.lock (want, have): {wrong}"
