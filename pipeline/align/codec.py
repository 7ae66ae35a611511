"""Bytes for what the distributed alignment stores between its tasks: a tour's fixed model and
gauge, its sample chunks, a block's sums and the estimator's state.

Each is plain arrays (:func:`pack`: no pickle, a stored blob can never run code), float64 kept
exactly, so a round computed from stored blobs equals the in-process one.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields
from typing import Any

import numpy as np
import numpy.typing as npt

from pipeline.align.blocks import BlockSums, SampleChunk
from pipeline.align.estimator import AlignmentState, RoundRequest
from pipeline.align.model import TourModel, TourParams
from pipeline.align.samples import TourGauge

IntArray = npt.NDArray[np.int64]


#: Format tag and version of :func:`pack`.
_MAGIC = b"GNA1"
#: Integer arrays are stored this narrow (checked) and widened back to int64 on reading.
_NARROW = {"category": np.int8, "knot": np.int32, "index": np.int32, "gauge_count": np.int32}


def pack(**arrays: npt.ArrayLike) -> bytes:
    """Arrays as bytes: a JSON header (name, dtype, shape) and the raw little-endian buffers.

    Not ``np.savez``: a block task decodes thousands of small chunks per pass, and measured on
    a 0.09 km^2 city, npz's per-array zip entry and header parsing took 80 % of the run.
    """
    header: list[list[Any]] = []
    buffers: list[bytes] = []
    for name, value in arrays.items():
        a = np.asarray(value)
        narrow = _NARROW.get(name)
        if narrow is not None and a.size:
            info = np.iinfo(narrow)
            if a.min() < info.min or a.max() > info.max:
                raise ValueError(f"{name} does not fit {np.dtype(narrow).name}")
            a = a.astype(narrow)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)  # tobytes() is C order
        header.append([name, a.dtype.str, list(a.shape)])
        buffers.append(a.tobytes())
    head = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([_MAGIC, len(head).to_bytes(4, "little"), head, *buffers])


def unpack(blob: bytes) -> dict[str, npt.NDArray[Any]]:
    if blob[:4] != _MAGIC:
        raise ValueError("not a GNMap alignment blob")
    n = int.from_bytes(blob[4:8], "little")
    offset = 8 + n
    out: dict[str, npt.NDArray[Any]] = {}
    for name, dtype, shape in json.loads(blob[8:offset]):
        dt = np.dtype(dtype)
        count = math.prod(shape)
        a = np.frombuffer(blob, dtype=dt, count=count, offset=offset).reshape(shape)
        offset += count * dt.itemsize
        out[name] = a.astype(np.int64) if name in _NARROW else a.astype(dt.newbyteorder("="))
    if offset != len(blob):
        raise ValueError("truncated or oversized alignment blob")
    return out


def encode_tour(model: TourModel, gauge: TourGauge) -> bytes:
    return pack(
        path=model.path,
        pivot_xy=model.pivot_xy,
        knots_s=model.knots_s,
        gauge_cells_ij=gauge.gauge_cells_ij,
        gauge_count=gauge.gauge_count,
        gauge_design_sum=gauge.gauge_design_sum,
        gauge_normal=gauge.gauge_normal,
        lever_m=gauge.lever_m,
    )


def decode_tour(blob: bytes) -> tuple[TourModel, TourGauge]:
    a = unpack(blob)
    model = TourModel(a["path"], a["pivot_xy"], a["knots_s"])
    gauge = TourGauge(
        a["gauge_cells_ij"], a["gauge_count"], a["gauge_design_sum"], a["gauge_normal"], float(a["lever_m"])
    )
    return model, gauge


def encode_chunk(chunk: SampleChunk) -> bytes:
    return pack(**{f.name: getattr(chunk, f.name) for f in fields(SampleChunk)})


def decode_chunk(blob: bytes) -> SampleChunk:
    a = unpack(blob)
    kx, ky = (int(v) for v in a.pop("key"))
    return SampleChunk((kx, ky), **a)


def encode_sums(sums: BlockSums) -> bytes:
    return pack(**{f.name: getattr(sums, f.name) for f in fields(BlockSums)})


def decode_sums(blob: bytes) -> BlockSums:
    return BlockSums(**unpack(blob))


def encode_state(state: AlignmentState) -> bytes:
    r = state.request
    arrays: dict[str, npt.ArrayLike] = {
        "values": r.params.values,
        "start": r.params.start,
        "n_knots": r.params.n_knots,
        "scalars": np.array([r.scale_m, r.max_correction_m]),
        "flags": np.array([state.reductions, state.converged, state.done], dtype=np.int64),
    }
    if r.previous is not None:
        arrays["previous"] = r.previous.values
    if state.rms_before_m is not None:
        arrays["rms_before_m"] = state.rms_before_m
    if state.free is not None:
        arrays["free"] = state.free
    return pack(**arrays)


def decode_state(blob: bytes) -> AlignmentState:
    a = unpack(blob)
    params = TourParams(a["values"], a["start"], a["n_knots"])
    previous = TourParams(a["previous"], a["start"], a["n_knots"]) if "previous" in a else None
    scale_m, max_correction_m = (float(v) for v in a["scalars"])
    reductions, converged, done = (int(v) for v in a["flags"])
    return AlignmentState(
        RoundRequest(params, previous, scale_m, max_correction_m),
        reductions,
        a.get("rms_before_m"),
        bool(converged),
        bool(done),
        a.get("free"),
    )
