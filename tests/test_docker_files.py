"""The Docker files cannot be built here (no engine): check they reference what exists."""

from __future__ import annotations

import re

from cli import build_parser
from tests.conftest import REPO_ROOT

DOCKER = REPO_ROOT / "docker"


def test_dockerfiles_copy_existing_paths_and_run_real_commands() -> None:
    commands = set(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    for name in ("Dockerfile", "Dockerfile.train"):
        text = (DOCKER / name).read_text()
        for src in re.findall(r"^COPY (?!--from=)(.+) \./?\S*$", text, flags=re.M):  # not a stage's output
            for path in src.split():
                assert (REPO_ROOT / path).exists(), f"{name} copies missing {path}"
        cmd = re.search(r'^CMD \["(\w+)"', text, flags=re.M)
        assert cmd and cmd.group(1) in commands, f"{name} runs an unknown gnmap command"
        assert "USER gnmap" in text  # non-root
    assert "torch" not in (DOCKER / "Dockerfile").read_text().replace("no torch", "")


def test_dockerfiles_copy_every_package_the_project_installs() -> None:
    """A package missing from an image fails only when a command imports it there."""
    import tomllib

    include = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = [p.rstrip("*") for p in include["include"]]
    for name in ("Dockerfile", "Dockerfile.train"):
        copied = set(re.findall(r"^COPY (\w+) \./\1$", (DOCKER / name).read_text(), flags=re.M))
        assert set(packages) <= copied, f"{name} does not copy {sorted(set(packages) - copied)}"


def test_dockerfiles_install_their_lock_hash_checked() -> None:
    """Each image installs the exact versions of its own lock (scripts/lock.sh); the only other pip
    installs are torch by its pinned version and the project itself, with no dependencies."""
    torch = re.search(r"^torch==\S+$", (REPO_ROOT / "constraints.txt").read_text(), flags=re.M)
    assert torch
    for name, lock in (("Dockerfile", "requirements-worker.lock"), ("Dockerfile.train", "requirements-train.lock")):
        text = (DOCKER / name).read_text().replace("\\\n", " ")
        assert re.search(rf"^COPY docker/{re.escape(lock)} \./docker/$", text, flags=re.M), f"{name} lacks {lock}"
        installs = [i.split() for i in re.findall(r"pip install --no-cache-dir ([^&\n]*)", text)]
        assert installs[0] == ["--require-hashes", "--no-deps", "-r", f"docker/{lock}"], name
        assert installs[-1] == ["--no-deps", "--no-build-isolation", "."], name  # built by the locked setuptools
        for args in installs[1:-1]:
            assert args == ["-c", "constraints.txt", torch.group()], f"{name}: unlocked pip install {args}"
        assert len(installs) == (3 if name == "Dockerfile.train" else 2), name
        assert len(re.findall(r"pip install", text)) == len(installs), f"{name}: a pip install without --no-cache-dir"
        assert "&& pip check" in text, name


def test_compose_runs_real_commands_on_images_it_builds() -> None:
    import yaml

    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = compose["services"]
    assert {"postgres", "prefect-server", "dask-scheduler", "dask-worker", "gnmap"} <= set(services)
    built = {s["image"]: s["build"] for s in services.values() if "build" in s}
    for build in built.values():
        assert (DOCKER / build["context"] / build["dockerfile"]).is_file()
    for name, svc in services.items():
        image = svc["image"]
        assert image in built or re.fullmatch(r"[\w./-]+:\d[\w.-]*", image), f"{name}: unpinned image {image}"
        if "command" in svc:  # the image's entrypoint is gnmap: the command must parse
            try:
                build_parser().parse_args(svc["command"])
            except SystemExit as exc:
                raise AssertionError(f"{name}: gnmap rejects {svc['command']}") from exc
        if "entrypoint" in svc:
            assert svc["entrypoint"][0] in {"prefect", "dask"}, f"{name}: unknown entrypoint"
        for mount in svc.get("volumes", []):
            src = mount.split(":")[0]
            if src.startswith("."):
                assert (DOCKER / src).exists(), f"{name} mounts missing {src}"
        for port in svc.get("ports", []):
            assert port.startswith("127.0.0.1:"), f"{name} publishes {port} beyond loopback"
        env = svc.get("environment", {})
        if "GNMAP_DB_URL" in env:
            assert env["GNMAP_DB_URL"].startswith("postgresql+psycopg2://")
            assert env["PREFECT_API_URL"] == "http://prefect-server:4200/api"
    assert services["dask-worker"]["entrypoint"][:3] == ["dask", "worker", "tcp://dask-scheduler:8786"]
    assert "8786" in services["dask-scheduler"]["entrypoint"]


def test_compose_entrypoints_use_options_the_installed_tools_have() -> None:
    import subprocess
    import sys
    from pathlib import Path

    import yaml

    services = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    bin_dir = Path(sys.executable).parent
    for name, svc in services.items():
        if "entrypoint" not in svc:
            continue
        argv = svc["entrypoint"]
        words = [a for a in argv[1:] if not a.startswith("-")][: 2 if argv[0] == "prefect" else 1]
        helptext = subprocess.run(
            [str(bin_dir / argv[0]), *words, "--help"], capture_output=True, text=True, timeout=120, check=True
        ).stdout
        for flag in (a for a in argv if a.startswith("--")):
            assert flag in helptext, f"{name}: `{' '.join([argv[0], *words])}` has no option {flag}"


def test_the_worker_image_builds_the_review_page_where_gnmap_view_reads_it() -> None:
    """Issue 26: the image had no web/ and no Node build, so `gnmap view` had no page in it."""
    text = (DOCKER / "Dockerfile").read_text()
    assert re.search(r"^FROM node:\d[\w.-]* AS web$", text, flags=re.M)  # a pinned Node stage
    assert "npm ci" in text and "npm run build" in text  # from web/package-lock.json
    assert re.search(r"^COPY --from=web /web/dist \./web/dist$", text, flags=re.M)
    workdir = re.findall(r"^WORKDIR (\S+)$", text, flags=re.M)[-1]
    assert f"GNMAP_WEB_DIR={workdir}/web/dist" in text  # the installed package finds it there
    assert (REPO_ROOT / "web" / "package-lock.json").is_file()


def test_compose_publishes_the_review_page_and_mounts_an_inbox_on_the_host_loopback() -> None:
    import yaml

    services = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    review = services["review"]
    assert review["command"][0] == "view" and review["environment"]["GNMAP_VIEW_BIND"] == "0.0.0.0"
    assert review["ports"] == ["127.0.0.1:8765:8765"] and "--port" in review["command"]
    assert "./inbox:/data/incoming:ro" in services["gnmap"]["volumes"] and (DOCKER / "inbox").is_dir()


def test_compose_validates_and_publishes_on_the_host_loopback_only() -> None:
    """``docker-compose config`` (Debian's docker-compose, no engine needed) checks the file
    against the Compose schema and resolves it; every port it publishes binds 127.0.0.1. Required
    in CI (scripts/ensure_compose.sh), else skipped."""
    import os
    import shutil
    import subprocess

    import pytest
    import yaml

    tool = shutil.which("docker-compose")
    if tool is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose must be installed in CI (scripts/ensure_compose.sh)")
        pytest.skip("docker-compose is not installed")
    run = subprocess.run(
        [tool, "-f", str(DOCKER / "compose.yaml"), "config"], capture_output=True, text=True, timeout=60, check=False
    )
    assert run.returncode == 0, run.stderr
    resolved = yaml.safe_load(run.stdout)["services"]
    published = {name: service.get("ports", []) for name, service in resolved.items()}
    assert published["review"] and published["prefect-server"]
    for name, ports in published.items():
        for port in ports:
            # "HOST:PUBLISHED:TARGET[/proto]" or the long form; "PUBLISHED:TARGET" binds every interface
            if isinstance(port, dict):
                host = port.get("host_ip", "")
            else:
                host = str(port).split(":")[0] if str(port).count(":") >= 2 else ""
            assert host == "127.0.0.1", (name, port)
