"""The exact versions CI tested, and how the installed ones compare (`ttf-vla doctor`).

`demo.txt` is the README's first command's set (core + libero), `dev.txt` the tests' (every extra); both are
written by `make lock` from pyproject.toml's ranges and `constraints.in`, with hashes, for CPython 3.11 on
x86_64 Linux. The tests' set is resolved within the demo's, so a package has one version in both.
`reference.txt` pins, with hashes, the tests' references that cannot share that resolution (openpi-client wants
numpy < 2), installed without their dependencies beside the tests' set.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

LOCKS = Path(__file__).parent
DEMO_LOCK = LOCKS / "demo.txt"
DEV_LOCK = LOCKS / "dev.txt"
REFERENCE_LOCK = LOCKS / "reference.txt"
DISTRIBUTION = "ttf-vla"

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")
_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")
_EXTRA = re.compile(r"""extra\s*==\s*["']([^"']+)["']""")


def normalize(name: str) -> str:
    """A distribution name as the lock writes it (PEP 503: lower case, runs of -_. as one -)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_lock(path: str | Path = DEV_LOCK) -> dict[str, str]:
    """{name: version} of a lock file; a clear error if it is missing or pins nothing."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no lock file at {path} (this install of ttf-vla lacks its package data)")
    pins = {normalize(m.group(1)): m.group(2) for m in map(_PIN.match, path.read_text().splitlines()) if m}
    if not pins:
        raise ValueError(f"{path} pins no package (expected lines like 'torch==2.14.1 \\')")
    return pins


def installed_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def direct_dependencies() -> list[tuple[str, str | None]]:
    """(name, extra or None) of every direct dependency the installed ttf-vla declares, in its order; one the
    core and an extra both name is a core one, one several extras name lists them ("libero, serve")."""
    try:
        requires = metadata.requires(DISTRIBUTION) or []
    except metadata.PackageNotFoundError:
        raise RuntimeError(f"{DISTRIBUTION} is not installed as a distribution (pip install -e . from the repository)") from None
    extras: dict[str, list[str] | None] = {}  # name -> its extras, None for a core dependency
    for requirement in requires:
        name = normalize(_NAME.match(requirement).group(1))
        extra = _EXTRA.search(requirement)
        if name == DISTRIBUTION:
            continue
        if extra is None:
            extras[name] = None
        elif extras.setdefault(name, []) is not None and extra.group(1) not in extras[name]:
            extras[name].append(extra.group(1))
    return [(name, None if named is None else ", ".join(named)) for name, named in extras.items()]


@dataclass(frozen=True)
class VersionRow:
    name: str
    extra: str | None  # None: a core dependency
    installed: str | None  # None: not installed
    locked: str | None  # None: not in the lock

    @property
    def differs(self) -> bool:
        """Installed, at another version than the lock's (an extra left out is not a difference)."""
        return self.installed is not None and self.installed != self.locked


def direct_rows(lock: str | Path = DEV_LOCK) -> list[VersionRow]:
    pins = read_lock(lock)
    return [VersionRow(name, extra, installed_version(name), pins.get(name)) for name, extra in direct_dependencies()]


def drifted_packages(lock: str | Path = DEV_LOCK) -> list[VersionRow]:
    """Every installed distribution whose version is not the lock's, new ones (not in the lock) included. The
    tests' references (reference.txt) count as locked beside the tests' set."""
    pins = read_lock(lock)
    if Path(lock) == DEV_LOCK and REFERENCE_LOCK.is_file():
        pins = {**read_lock(REFERENCE_LOCK), **pins}
    rows = {}
    for dist in metadata.distributions():
        name = normalize(dist.metadata["Name"] or "")
        if name and name not in (DISTRIBUTION, "pip") and dist.version != pins.get(name):  # pip installs, it is not locked
            rows[name] = VersionRow(name, None, dist.version, pins.get(name))
    return [rows[name] for name in sorted(rows)]
