"""The operator screenshots in docs/results/: the terminal while `gnmap rebuild` runs, and the
dashboard's run history. Needs `make demo` first (its database and its background Prefect server),
tmux, and Chromium (scripts/ensure_chromium.sh).

    .venv/bin/python scripts/docs_screenshots.py [--db out/demo/gnmap.sqlite] [--out docs/results]

The terminal is a real one: `gnmap rebuild` runs in a tmux pane (110 x 10), whose screen, colours
included, is read at the first partial "tiles fused" count and at the end, rendered by rich to SVG
and by headless Chromium to PNG (terminal-progress.png: the two frames one above the other). The
dashboard: the background server's runs list (dashboard-history.png), which holds every command
run against it, the demo's included.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from review.browser import headless_chromium  # noqa: E402

COLUMNS, ROWS = 110, 10
SESSION = "gnmap-docs"


def _pane() -> str:
    return subprocess.run(
        ["tmux", "capture-pane", "-t", SESSION, "-p", "-e"], capture_output=True, text=True, check=True
    ).stdout


def _plain(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def terminal_frames(db: Path, timeout_s: float = 300.0) -> list[str]:
    """The pane's screen at the first partial tile count and once the command has ended."""
    gnmap = ROOT / ".venv" / "bin" / "gnmap"
    command = (
        f"cd {shlex.quote(str(ROOT))} && {gnmap} rebuild --db {shlex.quote(str(db))}; echo; echo '[done]'; sleep 600"
    )
    subprocess.run(["tmux", "kill-session", "-t", SESSION], capture_output=True)
    subprocess.run(
        ["tmux", "new-session", "-d", "-s", SESSION, "-x", str(COLUMNS), "-y", str(ROWS), command], check=True
    )
    frames: list[str] = []
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            screen = _pane()
            fused = re.search(r"tiles fused\D+(\d+)/(\d+)", _plain(screen))
            if not frames and fused and 0 < int(fused.group(1)) < int(fused.group(2)):
                frames.append(screen)
            if "[done]" in _plain(screen):
                frames.append(screen.split("\n[done]")[0] if "\n[done]" in screen else screen)
                return frames
            time.sleep(0.2)
        raise RuntimeError(f"gnmap rebuild did not end in {timeout_s:.0f} s:\n{_plain(_pane())}")
    finally:
        subprocess.run(["tmux", "kill-session", "-t", SESSION], capture_output=True)


def render_terminal(frames: list[str], out: Path, workdir: Path) -> None:
    from rich.console import Console
    from rich.text import Text

    with open(os.devnull, "w") as sink:
        console = Console(record=True, width=COLUMNS, file=sink, force_terminal=True)
        for i, frame in enumerate(frames):
            if i:
                console.print(Text("─" * COLUMNS, style="dim"))
            console.print(Text.from_ansi(frame.rstrip("\n")))
    svg = workdir / "terminal.svg"
    svg.write_text(console.export_svg(title="gnmap rebuild --db out/demo/gnmap.sqlite"))
    width, height = (int(float(v)) for v in re.search(r'viewBox="0 0 ([\d.]+) ([\d.]+)"', svg.read_text()).groups())
    with headless_chromium(workdir / "chromium", (width + 20, height + 20)) as d:
        d.get(svg.as_uri())
        time.sleep(1.0)
        d.save_screenshot(str(out))
    _crop_to_content(out)


def _crop_to_content(png: Path) -> None:
    """The picture without the page's white margin (the browser's window is wider than the SVG)."""
    from PIL import Image, ImageChops

    image = Image.open(png).convert("RGB")
    box = ImageChops.difference(image, Image.new("RGB", image.size, (255, 255, 255))).getbbox()
    if box is not None:
        image.crop(box).save(png)


def render_dashboard(out: Path, workdir: Path) -> None:
    from cli.common import server_home
    from runtime.prefect_server import running_server

    record = running_server(server_home())
    if record is None:
        raise RuntimeError(f"no background Prefect server for {server_home()}: run `make demo` first")
    url = record.url
    with headless_chromium(workdir / "chromium-dash", (1400, 1500)) as d:
        d.get(f"{url}/v2/runs")
        body = lambda: d.find_element("tag name", "body").text  # noqa: E731
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "gnmap-rebuild" not in body():
            time.sleep(0.5)
        time.sleep(2.0)  # let the run bars draw
        d.save_screenshot(str(out))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--db", type=Path, default=ROOT / "out" / "demo" / "gnmap.sqlite", help="the demo's database")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results", help="where the PNGs go")
    args = parser.parse_args()
    if not args.db.is_file():
        print(f"no database at {args.db}: run `make demo` first", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="gnmap-shots-") as tmp:
        render_terminal(terminal_frames(args.db.resolve()), args.out / "terminal-progress.png", Path(tmp))
        render_dashboard(args.out / "dashboard-history.png", Path(tmp))
    print(f"wrote {args.out / 'terminal-progress.png'} and {args.out / 'dashboard-history.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
