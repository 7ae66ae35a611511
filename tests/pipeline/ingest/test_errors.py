"""Tests for pipeline.ingest.errors: TourFormatError's message and pickling."""

from __future__ import annotations

import pickle

import pytest

from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.gnmap_tour import parse_tour
from tests.pipeline.ingest.tour_samples import make_tour


def test_error_message_format_and_pickle() -> None:
    obj = make_tour()
    obj["frames"][3]["elements"][2]["category"] = "lane"
    with pytest.raises(TourFormatError) as info:
        parse_tour(obj, file="tours.jsonl")
    err = info.value
    assert isinstance(err, ValueError)
    assert str(err) == (
        "tours.jsonl: tour 'veh042-20261201T0815Z' frame 3 element 2: "
        "category 'lane' is not one of ped_crossing, divider, boundary"
    )
    assert str(TourFormatError("empty file", file="a.jsonl")) == "a.jsonl: empty file"
    assert str(TourFormatError("x", file="a.jsonl", line=3, tour_id="t")) == "a.jsonl:3: tour 't': x"
    clone = pickle.loads(pickle.dumps(err))
    assert (clone.reason, clone.tour_id, clone.frame_index, clone.element_index) == (err.reason, err.tour_id, 3, 2)
    assert str(clone) == str(err)
