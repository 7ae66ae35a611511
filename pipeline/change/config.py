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
    """The age rule of a region: a window, and a per-element change test that drops stale evidence.

    The change test (:func:`pipeline.change.detect.detect_tile_changes`) cuts what the tours drew
    into pieces of elements (``piece_m`` squares), gives every piece one observation per tour that
    sensed it, in time order (drawn or missed), and runs Page's CUSUM on each piece: a removal
    where the piece's state before was "present", an addition where it was "absent". A tour draws
    a present piece with probability ``p`` and an absent one with ``q`` (a ghost); both are
    estimated from the tile's own observations per class (a two-component binomial mixture whose
    priors are ``hit_prob`` and ``ghost_prob``) and ``p`` per piece from its own record before the
    change (an occlusion that repeats on every pass makes each miss weaker evidence). The alarm
    threshold ``h`` (nats) follows from the false-change budget: a CUSUM raises a false alarm at
    most once in ``e^h`` observations (Lorden 1971), so with ``n`` piece observations per night in
    a tile of ``a`` km^2, ``h = ln(n / (budget * a / 10))``. The state before the change must be
    established at the same ``h`` (a piece whose first tours happened to miss it is not "absent").

    Attributes:
        window_days: tours that started more than this before the tile's ``min_recent_tours``-th
            newest tour do not count, as long as ``min_recent_tours`` newer ones remain (None: no
            window).
        min_recent_tours: the window never leaves a tile with fewer tours than this.
        detect: run the change test (off: every tour in the window counts the same).
        hit_prob: prior of the probability that a tour passing an element draws a piece of it.
        ghost_prob: prior of the probability that a tour draws a piece where no element is.
        false_changes_per_10km2_night: the budget of false changes the threshold is derived from.
        min_tours_before, min_tours_after: observations at least on each side of a change.
        piece_m: edge of the squares (on the tile's grid) that cut drawn elements into pieces.
        dilation_px: a tour's drawn pixels are widened by this many pixels before they form pieces.
        sensed_margin_m: a tour's footprint is shrunk by this much before counting its misses:
            at the edge of its sensing range a tour misses far more than its hit rate says.
        min_area_m2: a changed area smaller than this is noise, not a change.
        stale_margin_m: around a detected change, the pre-change tours' evidence (drawings and
            footprint) is dropped this far out, so that the fusion sees only post-change tours.
        moved_within_m: a removed and an added area of one class closer than this are one
            change, ``moved``.
        aside_within_m: a tour that drew an element of the class this close to a piece did not
            miss it: it drew it aside (residual pose error). A line whose tours' drawings shift
            across by this much is tested as moved by their offsets (the shift test); a shift
            under half of it is not claimed.
    """

    window_days: float | None = None
    min_recent_tours: int = 3
    detect: bool = True
    hit_prob: float = 0.6
    ghost_prob: float = 0.05
    false_changes_per_10km2_night: float = 1.0
    min_tours_before: int = 4
    min_tours_after: int = 3
    piece_m: float = 6.4
    dilation_px: int = 1
    sensed_margin_m: float = 5.0
    min_area_m2: float = 2.0
    stale_margin_m: float = 2.0
    moved_within_m: float = 3.0
    aside_within_m: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "detect":
                if not isinstance(value, bool):
                    raise ValueError("detect must be true or false")
            elif f.name == "window_days" and value is None:
                continue
            elif isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number")
        for name in ("min_recent_tours", "min_tours_before", "min_tours_after", "dilation_px"):
            if not isinstance(getattr(self, name), int):
                raise ValueError(f"{name} must be an integer")
        if not 0.0 < self.ghost_prob < self.hit_prob < 1.0:
            raise ValueError("need 0 < ghost_prob < hit_prob < 1")
        if self.window_days is not None and not self.window_days > 0:
            raise ValueError("window_days must be > 0 (or None: no window)")
        if min(self.min_recent_tours, self.min_tours_before, self.min_tours_after) < 1:
            raise ValueError("min_recent_tours, min_tours_before and min_tours_after must be >= 1")
        if self.false_changes_per_10km2_night <= 0 or self.piece_m <= 0:
            raise ValueError("false_changes_per_10km2_night and piece_m must be > 0")
        if self.dilation_px < 0 or self.min_area_m2 < 0:
            raise ValueError("dilation_px and min_area_m2 must be >= 0")
        if min(self.stale_margin_m, self.moved_within_m, self.aside_within_m, self.sensed_margin_m) < 0:
            raise ValueError("the margins and distances must be >= 0")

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
