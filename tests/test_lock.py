"""requirements.lock against pyproject.toml: the tested install must be one that qhil's own ranges allow.

Both README commands and .ci/run install with ``-c requirements.lock``; ``pip install qhil`` without it
resolves pyproject.toml's ranges afresh.  The two must agree: every package pyproject.toml names (the
dependencies and the ``test`` extra) is pinned in the lock, at a version its range admits, and the lock
pins each package once, exactly (``name==version``).  The environment running this suite is then checked
against the lock for the packages qhil names directly.
"""
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["test"]]


def _lock() -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for n, line in enumerate((ROOT / "requirements.lock").read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)", line)
        assert m, f"requirements.lock:{n}: not 'name==version': {line!r}"
        name = canonicalize_name(m[1])
        assert name not in pins, f"requirements.lock:{n}: {m[1]} pinned twice"
        pins[name] = Version(m[2])
    return pins


def test_every_requirement_of_pyproject_is_pinned_in_the_lock_within_its_range():
    pins = _lock()
    problems = []
    for req in _requirements():
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{req} is not pinned in requirements.lock")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(f"requirements.lock pins {req.name}=={pins[name]}, outside pyproject.toml's {req}")
    assert not problems, "; ".join(problems) + " (refresh: bash .ci/refresh-lock)"


def test_the_lock_check_can_fail(tmp_path, monkeypatch):
    # A pin outside its range and a missing pin are both found (the check above, on a doctored copy).
    text = (ROOT / "requirements.lock").read_text()
    bad = re.sub(r"(?m)^numpy==.*$", "numpy==1.20.0", text)
    bad = re.sub(r"(?mi)^pymavlink==.*\n", "", bad)
    (tmp_path / "requirements.lock").write_text(bad)
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    with pytest.raises(AssertionError, match=r"numpy==1\.20\.0.*pymavlink|pymavlink.*numpy==1\.20\.0"):
        test_every_requirement_of_pyproject_is_pinned_in_the_lock_within_its_range()


def test_this_environment_is_the_locked_one_for_every_package_qhil_names():
    pins = _lock()
    off = []
    for req in _requirements():
        name = canonicalize_name(req.name)
        try:
            have = Version(metadata.version(req.name))
        except metadata.PackageNotFoundError:
            off.append(f"{req.name} not installed")
            continue
        if name in pins and have != pins[name]:
            off.append(f"{req.name} {have} installed, {pins[name]} locked")
    assert not off, ("this environment is not the tested install (install with -c requirements.lock, as the "
                     "README does): " + "; ".join(off))
