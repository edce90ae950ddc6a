"""The lock of the README's path: what it pins, how it agrees with pyproject.toml, and `ttf-vla doctor`."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from ttf_vla import locks
from ttf_vla.cli import main

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def declared() -> list[str]:
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    return [*project["dependencies"], *(r for reqs in project["optional-dependencies"].values() for r in reqs)]


def test_every_direct_dependency_is_bounded_below_the_next_major_of_its_locked_version():
    lock = locks.read_lock()
    for requirement in declared():
        name = locks.normalize(re.match(r"[A-Za-z0-9._-]+", requirement).group(0))
        if name == "ttf-vla" or "==" in requirement:  # the extras' self-reference; exact pins (MuJoCo)
            continue
        upper = re.search(r"<(\d+)(?:[,;\s]|$)", requirement)
        assert upper, f"{requirement}: not bounded below a major version"
        assert int(lock[name].split(".")[0]) == int(upper.group(1)) - 1, f"{requirement}: the lock has {lock[name]}"


def test_the_demo_lock_is_the_dev_lock_where_they_meet_and_pins_every_core_dependency():
    demo, dev = locks.read_lock(locks.DEMO_LOCK), locks.read_lock(locks.DEV_LOCK)
    assert {name: dev.get(name) for name in demo} == demo
    for requirement in declared():
        name = locks.normalize(re.match(r"[A-Za-z0-9._-]+", requirement).group(0))
        if name != "ttf-vla":
            assert name in dev, f"{name} is declared but not locked"
    assert demo["tokenizers"].split(".")[0] == "0" and demo["mujoco"] == "3.3.2"
    assert "transformers" not in demo and "pytest" in dev  # the demo's set is without the dev extra
    hashed = locks.DEMO_LOCK.read_text()
    assert hashed.count("==") == len(demo) and hashed.count("--hash=sha256:") >= len(demo)  # every pin has its hashes


def test_the_test_only_references_are_hashed_outside_the_resolution_and_their_imports_are_locked():
    """openpi-client wants numpy < 2: pinned with hashes in reference.txt, installed with --no-deps by the dev step;
    what it imports at run time (websockets, msgpack, numpy, typing_extensions) must then come from dev.txt."""
    reference, dev = locks.read_lock(locks.REFERENCE_LOCK), locks.read_lock(locks.DEV_LOCK)
    assert reference == {"openpi-client": "0.1.2"}
    text = locks.REFERENCE_LOCK.read_text()
    assert text.count("--hash=sha256:") >= 2 * len(reference)  # its wheel and its sdist
    assert not set(reference) & set(dev)  # outside the resolution, or it would hold a second version of something
    for name in ("websockets", "msgpack", "numpy", "typing-extensions"):
        assert name in dev, f"openpi-client imports {name}, which the tests' lock lacks"
    assert int(dev["websockets"].split(".")[0]) >= 11  # its `websockets.sync.client`
    makefile = (PYPROJECT.parent / "Makefile").read_text()
    assert "--require-hashes --no-deps -r $(LOCKS)/reference.txt" in makefile
    assert "openpi-client" not in locks.read_lock(locks.DEMO_LOCK)


def test_read_lock_refuses_a_missing_or_empty_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no lock file"):
        locks.read_lock(tmp_path / "none.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="pins no package"):
        locks.read_lock(tmp_path / "empty.txt")


def test_doctor_prints_each_direct_dependency_beside_the_lock_and_flags_a_difference(capsys, monkeypatch):
    lock = locks.read_lock()
    real = locks.installed_version
    # This venv is the lock's (`make test`): every direct dependency agrees.
    assert all(not row.differs for row in locks.direct_rows())
    main(["doctor"])
    out = capsys.readouterr().out
    assert re.search(rf"^tokenizers\s+{re.escape(lock['tokenizers'])}\s+{re.escape(lock['tokenizers'])}\s+ok$", out, re.M)
    assert "at the version CI tested" in out

    monkeypatch.setattr(locks, "installed_version", lambda name: "1.0.0" if name == "tokenizers" else real(name))
    code = main(["doctor"])
    out = capsys.readouterr().out
    assert re.search(rf"^tokenizers\s+1\.0\.0\s+{re.escape(lock['tokenizers'])}\s+DIFFERS from the lock$", out, re.M)
    assert "tokenizers: not the versions CI tested" in out
    assert code == 0 and main(["doctor", "--strict"]) == 1  # a difference fails only when asked to
    capsys.readouterr()


def test_doctor_lists_every_package_that_moved(capsys, monkeypatch):
    class Dist:
        def __init__(self, name, version):
            self.metadata, self.version = {"Name": name}, version

    lock = locks.read_lock()
    reference = locks.read_lock(locks.REFERENCE_LOCK)
    monkeypatch.setattr(locks.metadata, "distributions",
                        lambda: [Dist("numpy", "9.9.9"), Dist("Pillow", lock["pillow"]), Dist("brand_new", "1.0"), Dist("pip", "26"),
                                 Dist("openpi-client", reference["openpi-client"])])
    assert [(r.name, r.installed, r.locked) for r in locks.drifted_packages()] == [
        ("brand-new", "1.0", None), ("numpy", "9.9.9", lock["numpy"])]  # the tests' reference at its pin is no drift
    main(["doctor", "--all-packages"])
    out = capsys.readouterr().out
    assert "2 installed package(s) not at the lock's version:" in out and "(not in the lock)" in out


def test_starting_the_cli_imports_no_trainer():
    """`ttf-vla --help` and the embedded model's load must not need tokenizers' trainers (gone in tokenizers 1.0)."""
    code = ("import sys; from ttf_vla.cli import build_parser; build_parser(); "
            "from ttf_vla.models.defaults import default_checkpoint; from ttf_vla.models.openvla import load_checkpoint; "
            "load_checkpoint(default_checkpoint()); print(sorted(m for m in sys.modules if m.startswith('tokenizers.trainers')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
