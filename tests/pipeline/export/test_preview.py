"""The preview PNGs (pipeline/export/preview.py): written where asked, folder included, also for
a release of no features; a write that fails is an error, not a missing file later."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.core.elements import Category, MapElement
from pipeline.export.preview import render_before_after, render_preview


def test_a_release_of_no_features_gets_a_blank_picture_in_a_new_folder(tmp_path: Path) -> None:
    path = render_preview([], tmp_path / "previews" / "release-1.png")  # the folder does not exist yet
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (64, 64, 3) and (img == 255).all()


def test_elements_are_drawn_north_up(tmp_path: Path) -> None:
    line = MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [0.0, 20.0]]))
    img = cv2.imread(str(render_preview([line], tmp_path / "a" / "p.png")))
    assert img is not None and img.shape[0] > img.shape[1]  # a north-south line: a tall picture
    assert (img != 255).any()


def test_a_write_that_fails_raises(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(OSError):
        render_preview([], tmp_path / "file" / "release-1.png")
    with pytest.raises(OSError, match="cannot write"):  # a folder that takes no files: OpenCV says False
        render_before_after([], Path("/proc/gnmap-preview-test.png"))
