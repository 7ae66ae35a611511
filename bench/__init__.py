"""Benchmarks, beside the data flow (``gnmap bench ...``): each measures the shipped path (the
release builder :mod:`pipeline.release.builder`, or the service's own flows) and writes its
results to ``docs/results/``.

Quality: ``quality`` (the paper's table), ``sweep``, ``coverage``, ``bootstrap`` (paired
intervals), ``suite`` (the held-out and validation scenarios), ``families`` (held-out noise
families), ``crossing_groups``, ``freshness``, ``reproduce``, ``incremental_alignment``. Fitting:
``calibrate`` (confidence models). Speed and scale: ``model_speed`` (ONNX Runtime vs PyTorch),
``perf`` (the service on growing cities), ``perf_cluster`` (the nightly rebuild on a local Dask
cluster), ``alignment_blocks``.
"""
