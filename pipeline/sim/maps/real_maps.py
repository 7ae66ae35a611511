"""Registry of the real HD maps used as ground truth: where to find them and how to check them.

The files are read in place (never copied into the repository). :func:`locate_real_map` looks,
in order, in an explicit directory, ``$GNMAP_SHARED_DATA``, ``<repo>/../shared/data``,
``<cwd>/../shared/data`` and the cache directory (``$GNMAP_CACHE_DIR``, else
``$XDG_CACHE_HOME/gnmap``, else ``~/.cache/gnmap``), and verifies the file's sha256. A machine
without ``../shared`` fetches the pinned upstream file once with :func:`download_real_map`.
"""

from __future__ import annotations

import hashlib
import os
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.files import atomic_write

#: Environment variable naming the shared data directory (the folder holding ``relpath``).
SHARED_DATA_ENV = "GNMAP_SHARED_DATA"
#: Environment variable naming the download cache directory.
CACHE_DIR_ENV = "GNMAP_CACHE_DIR"
#: The repository root: the parent of the ``pipeline`` package directory.
REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True, slots=True)
class RealMapSource:
    """One real map file, pinned by content.

    Attributes:
        name: registry key.
        relpath: path of the file below a data directory (``shared/data`` or the cache).
        sha256: hex digest of the exact file.
        upstream_url: immutable (commit-pinned) download URL.
        license: licence and copyright line to credit.
    """

    name: str
    relpath: str
    sha256: str
    upstream_url: str
    license: str


KARLSRUHE = RealMapSource(
    name="lanelet2_karlsruhe",
    relpath="lanelet2_karlsruhe/mapping_example.osm",
    sha256="11561c763ed50322185139ec2dd041d6da72e1bd4e5fc3bb66f6b340d92c088f",
    upstream_url=(
        "https://raw.githubusercontent.com/fzi-forschungszentrum-informatik/Lanelet2/"
        "ae39c8d673264afac2339c4f0252df53a7ba82dd/lanelet2_maps/res/mapping_example.osm"
    ),
    license="BSD-3-Clause, Copyright 2018 FZI Forschungszentrum Informatik",
)

AV2_PITTSBURGH = RealMapSource(
    name="av2_pittsburgh_47896",
    relpath=("av2_pittsburgh_47896/log_map_archive_7fab2350-7eaf-3b7e-a39d-6937a4c1bede____PIT_city_47896.json"),
    sha256="f9bdab53ea529e0ebd64a96d5d7051c598d3c0f098df24366696c6ad7b1c0e48",
    upstream_url=(
        "https://raw.githubusercontent.com/argoverse/av2-api/b7321d1f/tests/unit/test_data/sensor/val/"
        "7fab2350-7eaf-3b7e-a39d-6937a4c1bede/map/"
        "log_map_archive_7fab2350-7eaf-3b7e-a39d-6937a4c1bede____PIT_city_47896.json"
    ),
    license="Argoverse 2 map data, CC BY-NC-SA 4.0 (via av2-api test data, MIT, Copyright (c) 2022 Argo AI)",
)

REAL_MAPS: dict[str, RealMapSource] = {KARLSRUHE.name: KARLSRUHE, AV2_PITTSBURGH.name: AV2_PITTSBURGH}


def default_cache_dir() -> Path:
    """``$GNMAP_CACHE_DIR``, else ``$XDG_CACHE_HOME/gnmap``, else ``~/.cache/gnmap``."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV])
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "gnmap"


def candidate_dirs(data_dir: Path | None = None) -> list[Path]:
    """The data directories :func:`locate_real_map` searches, in order (duplicates removed)."""
    dirs: list[Path] = []
    if data_dir is not None:
        dirs.append(Path(data_dir))
    if os.environ.get(SHARED_DATA_ENV):
        dirs.append(Path(os.environ[SHARED_DATA_ENV]))
    dirs += [REPO_ROOT.parent / "shared" / "data", Path.cwd().parent / "shared" / "data", default_cache_dir()]
    unique: list[Path] = []
    for d in dirs:
        if d not in unique:
            unique.append(d)
    return unique


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def locate_real_map(source: RealMapSource, data_dir: Path | None = None) -> Path:
    """Find a real map file and verify it.

    Args:
        source: the registry entry.
        data_dir: a directory to try first (it holds ``source.relpath``).

    Returns:
        The path of the first candidate that exists (see :func:`candidate_dirs`).

    Raises:
        FileNotFoundError: no candidate exists; the message lists the places and the remedies.
        ValueError: the first existing candidate has the wrong sha256 (a modified or truncated
            file is never used silently).
    """
    tried = []
    for d in candidate_dirs(data_dir):
        path = d / source.relpath
        tried.append(str(path))
        if path.is_file():
            actual = sha256_of(path)
            if actual != source.sha256:
                raise ValueError(f"{path}: sha256 {actual} does not match the pinned {source.sha256} ({source.name})")
            return path
    raise FileNotFoundError(
        f"real map {source.name!r} not found; tried: {', '.join(tried)}. Provide it by passing data_dir, "
        f"setting ${SHARED_DATA_ENV} to a folder holding {source.relpath}, placing it in ../shared/data, or "
        f"downloading it once with pipeline.sim.maps.real_maps.download_real_map (from {source.upstream_url})."
    )


def download_real_map(source: RealMapSource, cache_dir: Path | None = None, timeout_s: float = 60.0) -> Path:
    """Download the pinned upstream file into the cache and verify its sha256.

    For machines without ``../shared/data``; tests never call it. Writes atomically to
    ``cache_dir / source.relpath`` (default :func:`default_cache_dir`), which
    :func:`locate_real_map` then finds.

    Raises:
        ValueError: the downloaded bytes have the wrong sha256 (nothing is written).
        urllib.error.URLError: the download failed.
    """
    target = (cache_dir or default_cache_dir()) / source.relpath
    with urllib.request.urlopen(source.upstream_url, timeout=timeout_s) as response:
        data = response.read()
    actual = hashlib.sha256(data).hexdigest()
    if actual != source.sha256:
        raise ValueError(f"download of {source.upstream_url}: sha256 {actual} != pinned {source.sha256}")
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(target) as tmp:
        tmp.write_bytes(data)
    return target
