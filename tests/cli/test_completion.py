"""``gnmap completion bash``: the script completes commands, sub-commands and options in bash."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from cli import build_parser
from cli.completion import bash_script, command_table


def test_the_table_names_every_command_and_its_options() -> None:
    table = command_table(build_parser())
    assert {"ingest", "rebuild", "server", "bench", "--version"} <= set(table[""])
    assert {"start", "status", "stop"} <= set(table["server"]) and "--quick" in table["bench freshness"]
    assert "--db" in table["ingest"] and "--verbose" in table["rebuild"]


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")
@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("gnmap ben", {"bench"}),
        ("gnmap bench fresh", {"freshness"}),
        ("gnmap bench freshness --qu", {"--quick"}),
        ("gnmap ingest tours.jsonl --rep", {"--replace"}),  # a file name between is not a command
        ("gnmap server st", {"start", "status", "stop"}),
    ],
)
def test_bash_completes(tmp_path: Path, line: str, expected: set[str]) -> None:
    script = tmp_path / "gnmap.bash"
    script.write_text(bash_script(build_parser()))
    words = line.split()
    program = f"source {script}; COMP_WORDS=({' '.join(words)}); COMP_CWORD={len(words) - 1}; _gnmap; "
    program += 'printf "%s\\n" "${COMPREPLY[@]}"'
    out = subprocess.run(["bash", "-c", program], capture_output=True, text=True, check=True, timeout=30).stdout
    assert set(out.split()) == expected
