"""Fuzz test of the tour readers (issue 13): random truncations, nesting, byte flips, huge numbers,
bad bytes, wrong times and records over the size limit, over a bounded, seeded number of cases.
No input may raise, none may reach the reader's safety net
(:data:`~pipeline.ingest.reader.READER_BUG`, which would mean a reader bug), and the good tours of
the same file are never lost."""

from __future__ import annotations

import json
import random
from collections.abc import Callable
from pathlib import Path

import pytest

from pipeline.core.tours import GeoTour, Tour
from pipeline.ingest.errors import TourFormatError
from pipeline.ingest.limits import InputLimits
from pipeline.ingest.reader import READER_BUG, iter_tour_file
from tests.pipeline.ingest.tour_samples import geo_collection, make_tour

N_CASES = 400  # per layout; about 2 s in all


def _truncate(rng: random.Random, raw: bytes) -> bytes:
    return raw[: rng.randrange(len(raw))]


def _flip(rng: random.Random, raw: bytes) -> bytes:
    out = bytearray(raw)
    for _ in range(rng.randint(1, 8)):
        out[rng.randrange(len(out))] = rng.randrange(256)
    return bytes(out)


def _nest(rng: random.Random, raw: bytes) -> bytes:
    """Wrap a value (after a random ':' or '[') in deep brackets, balanced or not."""
    cuts = [i + 1 for i, b in enumerate(raw) if b in b":["]
    at = rng.choice(cuts)
    depth = rng.choice([10, 900, 5_000, 200_000])
    closing = b"]" * (depth if rng.random() < 0.7 else rng.randrange(depth))
    return raw[:at] + b"[" * depth + b"0" + closing + raw[at:].lstrip(b"0123456789.-e")


def _huge_number(rng: random.Random, raw: bytes) -> bytes:
    """Replace one number by one of up to 6,000 digits, a huge exponent, or a negative zero."""
    text = raw.decode("utf-8")
    digits = [i for i, c in enumerate(text) if c.isdigit() and (i == 0 or not text[i - 1].isalnum())]
    at = rng.choice(digits)
    end = at
    while end < len(text) and (text[end].isdigit() or text[end] in ".eE-+"):
        end += 1
    number = rng.choice(["9" * rng.randint(20, 6_000), "1e999", "-1e999", "1e-999", "-0", "1" + "0" * 309])
    return (text[:at] + number + text[end:]).encode("utf-8")


def _bad_bytes(rng: random.Random, raw: bytes) -> bytes:
    at = rng.randrange(len(raw))
    return raw[:at] + rng.choice([b"\x00", b"\\u0000", b"\xff\xfe", b"\xed\xa0\x80", b"\\ud800", b"\r"]) + raw[at:]


def _wrong_shapes(rng: random.Random, raw: bytes) -> bytes:
    """Replace a random JSON value (after a ':') by a value of another type."""
    text = raw.decode("utf-8")
    colons = [i for i, c in enumerate(text) if c == ":"]
    at = rng.choice(colons) + 1
    value = rng.choice(["null", "true", '"x"', "{}", "[]", "[[1,2],[3]]", '{"type":"FeatureCollection"}', "-1"])
    end = at
    depth = 0
    while end < len(text):  # skip the old value: up to the ',' or '}' that ends it at this depth
        c = text[end]
        if c in "[{":
            depth += 1
        elif c in "]}":
            if depth == 0:
                break
            depth -= 1
        elif c == "," and depth == 0:
            break
        end += 1
    return (text[:at] + value + text[end:]).encode("utf-8")


def _times(rng: random.Random, raw: bytes) -> bytes:
    """Replace every time of the record by one out of range, implausible or malformed."""
    text = raw.decode("utf-8")
    bad = rng.choice(
        [
            "2263-01-01T00:00:00Z",
            "9999-12-31T23:59:59Z",
            "0001-01-01T00:30:00+01:00",
            "1969-12-31T23:59:59Z",
            "2026-13-01T00:00:00Z",
            "",
            "2026-12-01T08:15:00",
        ]
    )
    return text.replace("2026-12-01T08:15:00Z", bad).encode("utf-8")


def _oversize(rng: random.Random, raw: bytes) -> bytes:
    """A long string in the record: over the (lowered) record size limit, or just under it."""
    n = rng.choice([FUZZ_RECORD_BYTES + 10, FUZZ_RECORD_BYTES - len(raw) - 40, 5 * FUZZ_RECORD_BYTES])
    return raw[:1] + b'"pad":"' + b"x" * max(n, 1) + b'",' + raw[1:]


#: The record size limit of the fuzz runs (``max_record_bytes``), low so that _oversize stays small.
FUZZ_RECORD_BYTES = 20_000

MUTATIONS: list[Callable[[random.Random, bytes], bytes]] = [
    _truncate,
    _flip,
    _nest,
    _huge_number,
    _bad_bytes,
    _wrong_shapes,
    _times,
    _oversize,
]


def _read_all(path: Path) -> list[Tour | GeoTour | TourFormatError]:
    records = list(iter_tour_file(path, InputLimits(max_record_bytes=FUZZ_RECORD_BYTES)))  # must not raise
    for r in records:
        assert isinstance(r, (Tour, GeoTour, TourFormatError)), type(r)
        if isinstance(r, TourFormatError):
            assert READER_BUG not in r.reason, r
    return records


@pytest.mark.parametrize("layout", ["jsonl", "single", "geojson"])
def test_no_mutated_input_raises_or_costs_a_good_tour(layout: str, tmp_path: Path) -> None:
    rng = random.Random(f"fuzz-{layout}")
    good = [json.dumps(make_tour(f"good-{i}", n_frames=2)).encode() for i in range(2)]
    after = json.dumps(make_tour("good-after", n_frames=2)).encode()
    victim = json.dumps(geo_collection() if layout == "geojson" else make_tour("victim", n_frames=2)).encode()
    path = tmp_path / "t.jsonl"
    for case in range(N_CASES):
        mutation = MUTATIONS[case % len(MUTATIONS)]
        bad = mutation(rng, victim)
        if layout == "single":  # the mutated record alone, as a whole-file document
            path.write_bytes(bad)
            assert _read_all(path), f"case {case} ({mutation.__name__}): nothing reported"
            continue
        path.write_bytes(b"\n".join([*good, bad, after]) + b"\n")
        records = _read_all(path)
        read = [r.tour_id for r in records if isinstance(r, Tour)]
        assert read[:2] == ["good-0", "good-1"], f"case {case} ({mutation.__name__}) lost a good tour"
        assert read[-1] == "good-after", f"case {case} ({mutation.__name__}): the tour after it was lost"
