"""The error of the ingest boundary: a tour (or a whole file) that does not follow its format.

:class:`TourFormatError` names where the problem is (file, line, tour, frame, element, feature)
and survives pickling, because flows hand rejections between processes.
"""

from __future__ import annotations

from typing import Any

#: Longest source file name stored, characters (Linux's PATH_MAX).
MAX_SOURCE_LENGTH = 4096
#: Longest rejection reason stored, characters (a reason quotes bad input, which may be huge).
MAX_REASON_LENGTH = 2000


def short_repr(value: object, limit: int = 60) -> str:
    """``repr(value)`` cut to about ``limit`` characters, for quoting bad input in a message."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def escaped_text(value: str, limit: int) -> str:
    """``value`` as storable text of at most ``limit`` characters: control characters, NULs and
    unpaired surrogates (from file names that are not UTF-8) written as backslash escapes, the
    rest kept; longer text is cut and ends in ``...``. PostgreSQL refuses NUL in text, and a
    rejection must be storable whatever the input held."""
    out = "".join(
        c
        if c.isprintable() and not 0xD800 <= ord(c) <= 0xDFFF
        else c.encode("unicode_escape", "backslashreplace").decode("ascii")
        for c in value[: limit + 1]
    )
    return out if len(out) <= limit else out[: limit - 3] + "..."


class TourFormatError(ValueError):
    """A tour (or a whole file) that does not follow ``gnmap-tour/1``.

    Attributes:
        file: the file name as given (``"<memory>"`` for in-memory objects).
        line: 1-based line of a JSON Lines file, ``None`` for single-document files.
        tour_id: the tour's id when it could be read, else ``None``.
        frame_index: 0-based frame index, ``None`` for tour- or file-level errors.
        element_index: 0-based element index within the frame, ``None`` above element level.
        feature_index: 0-based feature index in a GeoJSON FeatureCollection, else ``None``.
        reason: what is wrong, for humans.
    """

    def __init__(
        self,
        reason: str,
        *,
        file: str = "<memory>",
        line: int | None = None,
        tour_id: str | None = None,
        frame_index: int | None = None,
        element_index: int | None = None,
        feature_index: int | None = None,
    ) -> None:
        self.reason = reason
        self.file = file
        self.line = line
        self.tour_id = tour_id
        self.frame_index = frame_index
        self.element_index = element_index
        self.feature_index = feature_index
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        parts = [where + ":"]
        if self.tour_id is not None:
            parts.append(f"tour {short_repr(self.tour_id, 80)}")
        if self.frame_index is not None:
            parts.append(f"frame {self.frame_index}")
        if self.element_index is not None:
            parts.append(f"element {self.element_index}")
        if self.feature_index is not None:
            parts.append(f"feature {self.feature_index}")
        if len(parts) > 1:
            parts[-1] += ":"
        return " ".join([*parts, self.reason])

    def __reduce__(self) -> tuple[Any, ...]:
        # Keep the attributes across pickling (flows hand errors between processes).
        return (_rebuild_error, (self.reason, self.__dict__.copy()))


def _rebuild_error(reason: str, attrs: dict[str, Any]) -> TourFormatError:
    keys = ("file", "line", "tour_id", "frame_index", "element_index", "feature_index")
    return TourFormatError(reason, **{k: attrs.get(k) for k in keys if attrs.get(k) is not None})
