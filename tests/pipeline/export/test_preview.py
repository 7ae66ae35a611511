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
    assert img is not None and img.shape[2] == 3
    assert (img[28:-28] == 255).all()  # between its title and legend bands: nothing


def test_a_picture_has_a_title_a_legend_and_a_scale_bar(tmp_path: Path) -> None:
    from pipeline.export.preview import _scale_bar_m

    line = MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [200.0, 0.0]]))
    img = cv2.imread(str(render_preview([line], tmp_path / "p.png", title="release 3 (karlsruhe)")))
    assert img is not None
    assert (img[:28] != 255).any() and (img[-28:] != 255).any()  # the title; the legend and the bar
    assert _scale_bar_m(0.25, 840) == 20.0 and _scale_bar_m(1.0, 2400) == 200.0 and _scale_bar_m(0.1, 600) == 10.0


def test_elements_are_drawn_north_up(tmp_path: Path) -> None:
    line = MapElement(Category.DIVIDER, np.array([[0.0, 0.0], [0.0, 20.0]]))
    img = cv2.imread(str(render_preview([line], tmp_path / "a" / "p.png")))
    assert img is not None
    rows, cols = np.nonzero((img[28:-28] != 255).any(axis=2))  # the map, between title and legend
    assert np.ptp(rows) > 5 * max(np.ptp(cols), 1)  # a north-south line is drawn tall


def test_a_write_that_fails_raises(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(OSError):
        render_preview([], tmp_path / "file" / "release-1.png")
    with pytest.raises(OSError, match="cannot write"):  # a folder that takes no files: OpenCV says False
        render_before_after([], Path("/proc/gnmap-preview-test.png"))
