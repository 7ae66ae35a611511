"""The service layer: units of work between the flows and the database.

Each function is one or a few transactions that read rows through :mod:`db.queries`, call the plain
pipeline (``pipeline/``) for the work and write the result: ``regions`` (cities and their settings),
``ingest`` (tour files), ``fusion`` (which tiles a release fuses; a batch fused into the cache),
``releases`` (start, publish by area or incrementally, finish), ``alignment`` (the distributed tour
alignment), ``reading`` (exports, diffs, previews and the review page's layers), ``changes``
(detected changes with mappers' decisions). ``flows/`` calls these, one per task; ``db/`` only reads
and writes rows.
"""
