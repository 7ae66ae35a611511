"""The overhead benchmark's reading of a command's output (the benchmark itself runs servers:
`gnmap bench overhead`, about a minute)."""

from __future__ import annotations

from datetime import datetime

import pytest

from bench.command_overhead import OverheadReport, _flow_start


def test_the_flow_start_is_read_from_prefects_log_line() -> None:
    launched = datetime(2026, 12, 24, 16, 42, 0).timestamp()
    output = (
        "gnmap: started a Prefect server in the background: ...\n"
        "16:42:03.194 | INFO    | Flow run 'voracious-ladybug' - Beginning flow run 'voracious-ladybug' for flow 'x'\n"
        "16:42:05.221 | INFO    | Flow run 'voracious-ladybug' - Finished in state Completed()\n"
    )
    assert _flow_start(output, launched) - launched == pytest.approx(3.194, abs=1e-3)
    with pytest.raises(RuntimeError, match="no flow run start"):
        _flow_start("16:42:05.221 | INFO | Finished\n", launched)


def test_the_table_has_every_step() -> None:
    report = OverheadReport(12, 3, 14.4, 6.9, 5.0, 3.5, 21.9, 19.7, 3.6)
    table = report.markdown()
    assert "| `gnmap server start` (once; a new server) | 14.4 | - |" in table
    assert "median of 3 | 5.0 | 3.5 |" in table and "| 21.9 | 19.7 |" in table
