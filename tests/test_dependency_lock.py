"""The locks pin every package pyproject.toml needs, and this environment is the lock's.

requirements.lock (bootstrap, CI), docker/requirements-worker.lock and docker/requirements-train.lock
are written by scripts/lock.sh (docs/dependencies.md). A failure here means a lock is stale: rerun
`scripts/lock.sh` after changing pyproject.toml, then `scripts/bootstrap.sh`.
"""

from __future__ import annotations

import re
import tomllib
from functools import cache
from importlib import metadata

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from tests.conftest import REPO_ROOT

PYPROJECT = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
TORCH = "2.13.0"  # the CPU wheel of the development and CI machines; any other version is a CUDA build
# Each lock and the extras of pyproject.toml it installs (the base dependencies always).
LOCKS = {
    "requirements.lock": ("train", "postgres", "dev"),
    "docker/requirements-worker.lock": ("postgres",),
    "docker/requirements-train.lock": ("train", "postgres"),
}
# torch is pinned by version (constraints.txt) and installed on its own; the CUDA packages a PyPI
# build of torch pulls in are none of the lock's business (the lock is resolved for the CPU wheel).
NOT_LOCKED = re.compile(r"torch|nvidia-.*|triton")


@cache
def read_lock(rel: str) -> dict[str, tuple[Version, frozenset[str]]]:
    """name -> (version, sha256 hashes) of a `name==version --hash=sha256:...` requirements file."""
    pins: dict[str, tuple[Version, frozenset[str]]] = {}
    for line in (REPO_ROOT / rel).read_text().replace("\\\n", " ").splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9][\w.-]*)==(\S+)((?:\s+--hash=sha256:[0-9a-f]{64})*)", line)
        assert m, f"{rel}: not an exact pin with hashes: {line[:100]}"
        name = canonicalize_name(m[1])
        assert name not in pins, f"{rel}: {name} twice"
        pins[name] = (Version(m[2]), frozenset(re.findall(r"[0-9a-f]{64}", m[3])))
    return pins


def wanted(extras: tuple[str, ...]) -> list[Requirement]:
    """What pyproject.toml asks for with these extras, plus pip and the build backend (also locked)."""
    project = PYPROJECT["project"]
    reqs = [*project["dependencies"], "pip", *PYPROJECT["build-system"]["requires"]]
    for extra in extras:
        reqs += project["optional-dependencies"][extra]
    return [Requirement(r) for r in reqs]


def test_every_lock_line_is_an_exact_pin_with_hashes() -> None:
    for rel in LOCKS:
        pins = read_lock(rel)
        assert len(pins) > 100, rel
        for name, (_version, hashes) in pins.items():
            assert hashes, f"{rel}: {name} has no hash"
            assert not NOT_LOCKED.fullmatch(name), f"{rel} locks {name}: resolved for a CUDA build of torch?"


def test_torch_is_pinned_to_the_cpu_wheel_version() -> None:
    constraints = (REPO_ROOT / "constraints.txt").read_text()
    assert re.findall(r"^torch==(\S+)$", constraints, flags=re.M) == [TORCH]
    train = [Requirement(r) for r in PYPROJECT["project"]["optional-dependencies"]["train"]]
    assert [str(r.specifier) for r in train if r.name == "torch"] == [f"=={TORCH}"]
    assert f"torch=={TORCH}" in (REPO_ROOT / "docker" / "Dockerfile.train").read_text()


@pytest.mark.parametrize("rel", LOCKS)
def test_lock_pins_every_dependency_pyproject_names(rel: str) -> None:
    pins = read_lock(rel)
    for req in wanted(LOCKS[rel]):
        if NOT_LOCKED.fullmatch(req.name):
            continue
        name = canonicalize_name(req.name)
        assert name in pins, f"{rel} lacks {req}: run scripts/lock.sh"
        assert req.specifier.contains(pins[name][0], prereleases=True), f"{rel}: {name}=={pins[name][0]} not {req}"


def test_locks_agree_on_every_shared_package() -> None:
    full = read_lock("requirements.lock")
    for rel in LOCKS:
        for name, pin in read_lock(rel).items():
            assert full.get(name) == pin, f"{rel}: {name} {pin[0]} differs from requirements.lock"


def _closure(reqs: list[Requirement]) -> set[str]:
    """Names of the installed distributions these requirements need, transitively (markers evaluated
    here, as scripts/lock.sh resolves them: Python 3.11 on Linux)."""
    seen: dict[str, set[str]] = {}
    todo = [(r, set(r.extras)) for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]
    while todo:
        req, extras = todo.pop()
        name = canonicalize_name(req.name)
        if name in seen and extras <= seen[name]:
            continue
        seen.setdefault(name, set()).update(extras)
        for spec in metadata.requires(name) or []:
            sub = Requirement(spec)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in ("", *extras)):
                todo.append((sub, set(sub.extras)))
    return {n for n in seen if not NOT_LOCKED.fullmatch(n)}


@pytest.mark.parametrize("rel", LOCKS)
def test_lock_holds_exactly_what_the_dependencies_need(rel: str) -> None:
    """Nothing missing (pip check would fail) and nothing left over from a dependency since dropped."""
    need = _closure(wanted(LOCKS[rel]))
    have = set(read_lock(rel))
    assert not need - have, f"{rel} lacks {sorted(need - have)}: run scripts/lock.sh"
    assert not have - need, f"{rel} has unused {sorted(have - need)}: run scripts/lock.sh"


def test_this_environment_has_the_locked_versions() -> None:
    wrong = []
    for name, (version, _hashes) in read_lock("requirements.lock").items():
        try:
            installed = Version(metadata.version(name))
        except metadata.PackageNotFoundError:
            wrong.append(f"{name} (not installed)")
            continue
        if installed != version:
            wrong.append(f"{name} {installed} (lock: {version})")
    assert Version(metadata.version("torch")).public == TORCH
    assert not wrong, f"not the locked versions, rerun scripts/bootstrap.sh: {', '.join(wrong)}"
