"""The real-map registry (pipeline/sim/maps/real_maps.py): where a map file is looked for, the sha256
pin, and the download, without network (``file://`` URLs)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from pipeline.sim.maps import real_maps
from pipeline.sim.maps.real_maps import (
    CACHE_DIR_ENV,
    KARLSRUHE,
    REAL_MAPS,
    SHARED_DATA_ENV,
    RealMapSource,
    candidate_dirs,
    default_cache_dir,
    download_real_map,
    locate_real_map,
    sha256_of,
)

CONTENT = b"<osm version='0.6'></osm>\n"


def _source(upstream: Path | None = None, content: bytes = CONTENT) -> RealMapSource:
    return RealMapSource(
        name="test_map",
        relpath="test_map/map.osm",
        sha256=hashlib.sha256(content).hexdigest(),
        upstream_url=upstream.as_uri() if upstream else "file:///nonexistent/map.osm",
        license="CC0",
    )


def _put(data_dir: Path, content: bytes = CONTENT) -> Path:
    path = data_dir / "test_map" / "map.osm"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    return path


def test_the_registry_pins_karlsruhe_by_commit_and_sha256() -> None:
    assert REAL_MAPS["lanelet2_karlsruhe"] is KARLSRUHE
    assert len(KARLSRUHE.sha256) == 64 and int(KARLSRUHE.sha256, 16) >= 0
    assert KARLSRUHE.upstream_url.startswith("https://") and "/ae39c8d673264afac2339c4f0252df53a7ba82dd/" in (
        KARLSRUHE.upstream_url
    )


def test_found_through_the_shared_data_variable(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _put(isolated / "shared")
    monkeypatch.setenv(SHARED_DATA_ENV, str(isolated / "shared"))
    assert locate_real_map(_source()) == path
    assert candidate_dirs()[0] == isolated / "shared"


def test_without_the_variable_the_cache_is_searched(isolated: Path) -> None:
    path = _put(isolated / "cache")
    assert locate_real_map(_source()) == path
    assert candidate_dirs()[-1] == isolated / "cache"
    assert len(candidate_dirs()) == 3  # ../shared/data of the repository and of the cwd, the cache


def test_an_explicit_directory_comes_first(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _put(isolated / "shared", b"a different file")  # would fail the sha256 check if it were used
    monkeypatch.setenv(SHARED_DATA_ENV, str(isolated / "shared"))
    path = _put(isolated / "explicit")
    assert locate_real_map(_source(), data_dir=isolated / "explicit") == path
    dirs = candidate_dirs(isolated / "explicit")
    assert dirs[:2] == [isolated / "explicit", isolated / "shared"] and len(dirs) == len(set(dirs))


def test_a_missing_file_names_every_place_tried(isolated: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found; tried") as info:
        locate_real_map(_source(), data_dir=isolated / "explicit")
    for d in candidate_dirs(isolated / "explicit"):
        assert str(d / "test_map" / "map.osm") in str(info.value)
    assert SHARED_DATA_ENV in str(info.value) and "download_real_map" in str(info.value)


def test_a_modified_file_is_refused(isolated: Path) -> None:
    _put(isolated / "cache", CONTENT + b"<!-- edited -->")
    with pytest.raises(ValueError, match="does not match the pinned"):
        locate_real_map(_source())


def test_download_verifies_and_writes_into_the_cache(isolated: Path) -> None:
    upstream = isolated / "upstream.osm"
    upstream.write_bytes(CONTENT)
    source = _source(upstream)
    path = download_real_map(source)
    assert path == isolated / "cache" / source.relpath and path.read_bytes() == CONTENT
    assert sha256_of(path) == source.sha256
    assert locate_real_map(source) == path
    assert [p.name for p in path.parent.iterdir()] == ["map.osm"]  # no temporary file left


def test_download_with_the_wrong_sha256_writes_nothing(isolated: Path) -> None:
    upstream = isolated / "upstream.osm"
    upstream.write_bytes(b"tampered")
    with pytest.raises(ValueError, match="!= pinned"):
        download_real_map(_source(upstream), cache_dir=isolated / "cache")
    assert not (isolated / "cache").exists()


def test_default_cache_dir_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path / "explicit"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "explicit"
    monkeypatch.delenv(CACHE_DIR_ENV)
    assert default_cache_dir() == tmp_path / "xdg" / "gnmap"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "gnmap"


def _source_for(content: bytes, relpath: str = "toy/map.osm") -> real_maps.RealMapSource:
    return real_maps.RealMapSource("toy", relpath, hashlib.sha256(content).hexdigest(), "https://example.invalid/x", "")


def test_locate_real_map_order_and_checksum(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    content = b"<osm/>"
    source = _source_for(content)
    env_dir, explicit = tmp_path / "env", tmp_path / "explicit"
    for d in (env_dir, explicit):
        (d / "toy").mkdir(parents=True)
        (d / "toy" / "map.osm").write_bytes(content)
    monkeypatch.setenv(real_maps.SHARED_DATA_ENV, str(env_dir))
    monkeypatch.setenv(real_maps.CACHE_DIR_ENV, str(tmp_path / "cache"))
    assert real_maps.locate_real_map(source, explicit) == explicit / "toy" / "map.osm"
    assert real_maps.locate_real_map(source) == env_dir / "toy" / "map.osm"
    (env_dir / "toy" / "map.osm").write_bytes(b"<osm>tampered</osm>")
    with pytest.raises(ValueError, match="sha256"):
        real_maps.locate_real_map(source)
    assert real_maps.candidate_dirs()[-1] == tmp_path / "cache"


def test_locate_real_map_not_found(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(real_maps.SHARED_DATA_ENV, str(tmp_path))
    monkeypatch.setenv(real_maps.CACHE_DIR_ENV, str(tmp_path / "cache"))
    source = _source_for(b"x", relpath="does/not/exist-7c1e.osm")
    with pytest.raises(FileNotFoundError, match="download_real_map") as info:
        real_maps.locate_real_map(source)
    assert str(tmp_path / "does/not/exist-7c1e.osm") in str(info.value)
