"""`gnmap bench alignment-blocks` on a small city (0.06 km^2, 128 m blocks, about 8 s): the
alignment by blocks gives the joint estimate's corrections."""

from __future__ import annotations

import pytest

from cli import main


def test_blocks_give_the_joint_corrections_on_a_small_city(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "alignment-blocks", "--sizes-km2", "0.06", "--block-size-m", "128"]) == 0
    rows = [r.split("|")[1:-1] for r in capsys.readouterr().out.splitlines() if r.startswith("| 0.06 ")]
    assert [r[3].strip() for r in rows] == ["joint", "128 m blocks"]
    joint, blocks = rows
    assert int(blocks[4]) > 1 and int(blocks[5]) < int(joint[5])  # several blocks, each smaller than the whole
    assert all(r[9].strip() == "True" for r in rows)  # the same status per tour
    assert float(blocks[10]) < 1e-3  # metres: the corrections agree
