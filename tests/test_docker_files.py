"""The Docker files cannot be built here (no engine): check they reference what exists."""

from __future__ import annotations

import re

from flows.cli import build_parser
from tests.conftest import REPO_ROOT

DOCKER = REPO_ROOT / "docker"


def test_dockerfiles_copy_existing_paths_and_run_real_commands() -> None:
    commands = set(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    for name in ("Dockerfile", "Dockerfile.train"):
        text = (DOCKER / name).read_text()
        for src in re.findall(r"^COPY (.+) \./?\S*$", text, flags=re.M):
            for path in src.split():
                assert (REPO_ROOT / path).exists(), f"{name} copies missing {path}"
        cmd = re.search(r'^CMD \["(\w+)"', text, flags=re.M)
        assert cmd and cmd.group(1) in commands, f"{name} runs an unknown gnmap command"
        assert "USER gnmap" in text  # non-root
    assert "torch" not in (DOCKER / "Dockerfile").read_text().replace("no torch", "")
