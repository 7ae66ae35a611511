"""The servers a command starts for itself, on 127.0.0.1 and stopped by their own PID: a local
Prefect server (``prefect_server``, run under ``_server_guard``, which stops it when its parent dies)
and a local Dask scheduler with workers (``local_cluster``)."""
