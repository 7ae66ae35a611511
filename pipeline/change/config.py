"""How a region weighs tours by age: :class:`FreshnessConfig` (``docs/freshness.md``)."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

NS_PER_DAY = 86_400 * 10**9


@dataclass(frozen=True, slots=True)
class FreshnessConfig:
    """The age rule of a region: a window, and a per-tile change test that drops stale evidence.

    The change test (:func:`pipeline.change.detect.detect_tile_changes`) compares, per tile and
    class, the tours before a split time with the tours after it, pixel by pixel, as two
    hypotheses: the place kept its state (element present, or absent) through the split, or it
    switched at the split. A tour that sensed a pixel draws it with ``hit_prob`` if an element is
    there and with ``ghost_prob`` if not. Both sides must support the switch by at least
    ``min_evidence`` nats (log likelihood ratio): a removal needs post-change tours that passed
    and drew nothing (each such tour adds ``log((1 - ghost_prob) / (1 - hit_prob))``, 0.86 nats
    at the defaults) and pre-change tours that drew the element.

    Attributes:
        window_days: tours that started more than this before the newest tour of a tile do not
            count, as long as ``min_recent_tours`` newer ones remain (None: no window).
        min_recent_tours: the window never leaves a tile with fewer tours than this.
        detect: run the change test (off: every tour in the window counts the same).
        hit_prob: probability that a tour passing an element draws a given pixel of it (the
            tour-level detection rate times the chance that its line covers that pixel).
        ghost_prob: probability that a tour draws a given pixel where no element is (ghosts,
            a shifted copy of a nearby line, residual pose error).
        min_evidence: log likelihood ratio, nats, each side of the split must reach per pixel.
        min_tours_before, min_tours_after: tours at least on each side of a split.
        dilation_px: a tour's drawn pixels are widened by this many pixels before counting (a
            line 0.2 m off still supports its pixel).
        sensed_margin_m: a tour's footprint is shrunk by this much before counting its misses:
            at the edge of its sensing range a tour misses far more than its hit rate says, so
            a run of tours passing a place at the edge would look like a change.
        min_area_m2: a changed area smaller than this is noise, not a change.
        stale_margin_m: around a detected change, the pre-change tours' evidence (drawings and
            footprint) is dropped this far out, so that the fusion sees only post-change tours.
        moved_within_m: a removed and an added area of one class closer than this are one
            change, ``moved``.
        aside_within_m: a tour that drew an element of the class this close to a pixel did not
            miss it there: it drew it aside (residual pose error). Moves smaller than this are
            below what the tours can tell apart and are not claimed.
    """

    window_days: float | None = None
    min_recent_tours: int = 3
    detect: bool = True
    hit_prob: float = 0.6
    ghost_prob: float = 0.05
    min_evidence: float = 7.0
    min_tours_before: int = 4
    min_tours_after: int = 3
    dilation_px: int = 1
    sensed_margin_m: float = 5.0
    min_area_m2: float = 6.0
    stale_margin_m: float = 2.0
    moved_within_m: float = 3.0
    aside_within_m: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.ghost_prob < self.hit_prob < 1.0:
            raise ValueError("need 0 < ghost_prob < hit_prob < 1")
        if self.window_days is not None and not self.window_days > 0:
            raise ValueError("window_days must be > 0 (or None: no window)")
        if min(self.min_recent_tours, self.min_tours_before, self.min_tours_after) < 1:
            raise ValueError("min_recent_tours, min_tours_before and min_tours_after must be >= 1")
        if self.min_evidence <= 0 or self.dilation_px < 0 or self.min_area_m2 < 0:
            raise ValueError("min_evidence must be > 0, dilation_px and min_area_m2 >= 0")
        if min(self.stale_margin_m, self.moved_within_m, self.aside_within_m, self.sensed_margin_m) < 0:
            raise ValueError("the margins and distances must be >= 0")

    @property
    def hit_nats(self) -> float:
        """Evidence for 'present' of one tour that drew the pixel."""
        return math.log(self.hit_prob / self.ghost_prob)

    @property
    def miss_nats(self) -> float:
        """Evidence for 'absent' of one tour that sensed the pixel and did not draw it."""
        return math.log((1.0 - self.ghost_prob) / (1.0 - self.hit_prob))

    @property
    def window_ns(self) -> int | None:
        return None if self.window_days is None else round(self.window_days * NS_PER_DAY)

    @property
    def is_off(self) -> bool:
        """Every tour counts the same: today's fusion, bit for bit."""
        return self.window_days is None and not self.detect

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, obj: dict[str, Any] | None) -> FreshnessConfig:
        """A stored config; unknown keys are an error, missing ones take the defaults."""
        if not obj:
            return cls()
        known = {f.name for f in fields(cls)}
        unknown = set(obj) - known
        if unknown:
            raise ValueError(f"unknown freshness setting(s): {', '.join(sorted(unknown))}")
        return cls(**obj)

    def with_overrides(self, pairs: list[str]) -> FreshnessConfig:
        """``NAME=VALUE`` overrides (the CLI's ``--set``), values parsed as JSON."""
        known = {f.name for f in fields(self)}
        changes: dict[str, Any] = {}
        for pair in pairs:
            name, sep, text = pair.partition("=")
            if not sep or name not in known:
                raise ValueError(f"{pair!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(known))}")
            changes[name] = json.loads(text)
        return replace(self, **changes)

    def digest(self) -> str:
        """Short hash of the rule: part of every tile fusion's cache key."""
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:12]


#: No window, no change test: every tour counts the same.
TIMELESS = FreshnessConfig(detect=False)
