# GNMap city-scale deployment: PostgreSQL (map database and Prefect's), a Prefect server (API +
# UI), the pipeline worker serving the deployments (`gnmap serve`), a Dask scheduler and N Dask
# workers for the tile tasks. Not runnable on the development machines (no Docker engine);
# tests/test_docker_files.py checks that every command and path below exists.
#
#   docker compose -f docker/compose.yaml up -d --scale dask-worker=4
#   UI: http://127.0.0.1:4200   (published on the host's loopback only)
#   ingest: put tour files in docker/inbox/ (bind-mounted read-only at /data/incoming), then
#           docker compose -f docker/compose.yaml run --rm gnmap ingest /data/incoming/tours.jsonl
#   review: docker compose -f docker/compose.yaml --profile review up -d review
#           -> http://127.0.0.1:8765   (the latest release; published on the host's loopback only)
#
# Trust model (docs/security.md): the Prefect UI/API and the review page are the only published
# ports, on the host's loopback. PostgreSQL (5432) and the Dask scheduler (8786) publish nothing: only containers on
# this compose network reach them, and the Dask protocol runs pickled code without
# authentication, so everything on that network is trusted. The schedulers' and workers' HTTP
# servers (no dashboard) listen on each container's own loopback. GNMAP_PG_PASSWORD: the
# database password; "gnmap" is a development default, set a secret of your own.

x-gnmap-env: &gnmap-env
  # No password in the URL: flows pass the URL to their runs, whose parameters Prefect shows;
  # every process that connects takes the password from GNMAP_DB_PASSWORD (db/session.py).
  GNMAP_DB_URL: postgresql+psycopg2://gnmap@postgres:5432/gnmap
  GNMAP_DB_PASSWORD: ${GNMAP_PG_PASSWORD:-gnmap}
  GNMAP_DATA_DIR: /data
  PREFECT_API_URL: http://prefect-server:4200/api
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  ORT_DISABLE_TELEMETRY: "1"
  DO_NOT_TRACK: "1"

services:
  postgres:
    image: postgres:16.6-bookworm
    environment:
      POSTGRES_USER: gnmap
      POSTGRES_PASSWORD: ${GNMAP_PG_PASSWORD:-gnmap}
      POSTGRES_DB: gnmap
    volumes:
      - ./initdb:/docker-entrypoint-initdb.d:ro
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "gnmap"]
      interval: 5s
      retries: 20

  prefect-server:
    build: { context: .., dockerfile: docker/Dockerfile }
    image: gnmap-worker:0.1.0
    entrypoint: ["prefect", "server", "start", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://gnmap:${GNMAP_PG_PASSWORD:-gnmap}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT: "false"
      PREFECT_UI_API_URL: http://127.0.0.1:4200/api
      DO_NOT_TRACK: "1"
    ports:
      - "127.0.0.1:4200:4200"
    depends_on:
      postgres: { condition: service_healthy }

  dask-scheduler:
    image: gnmap-worker:0.1.0
    # --no-dashboard alone leaves an HTTP server (info pages) on 0.0.0.0:8787: keep it in-container
    entrypoint: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard", "--dashboard-address", "127.0.0.1:8787"]
    depends_on: [prefect-server]

  dask-worker:
    image: gnmap-worker:0.1.0
    entrypoint: ["dask", "worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]
    environment:
      <<: *gnmap-env
      GNMAP_THREADS: "2"  # ONNX Runtime threads per worker: the cores you give each worker container
    deploy:
      replicas: 2
      resources: { limits: { cpus: "2" } }
    volumes:
      - gnmap-data:/data
    depends_on: [dask-scheduler]

  gnmap:
    image: gnmap-worker:0.1.0
    command: ["serve", "--dask-address", "tcp://dask-scheduler:8786", "--cron", "0 2 * * *", "--timezone", "Europe/Berlin"]
    environment: *gnmap-env
    volumes:
      - gnmap-data:/data
      - ./inbox:/data/incoming:ro  # tour files from the host (docker/inbox/)
    depends_on:
      postgres: { condition: service_healthy }
      prefect-server: { condition: service_started }
      dask-scheduler: { condition: service_started }

  # The review page of the latest release (gnmap view): bound to 0.0.0.0 in the container, published
  # on the host's loopback only; it still answers only requests that name 127.0.0.1 or localhost.
  review:
    image: gnmap-worker:0.1.0
    profiles: ["review"]
    command: ["view", "--port", "8765"]
    environment:
      <<: *gnmap-env
      GNMAP_VIEW_BIND: 0.0.0.0
    ports:
      - "127.0.0.1:8765:8765"
    depends_on:
      postgres: { condition: service_healthy }

  # On demand: docker compose -f docker/compose.yaml run --rm train
  train:
    build: { context: .., dockerfile: docker/Dockerfile.train }
    image: gnmap-train:0.1.0
    profiles: ["training"]
    command: ["train", "--preset", "default", "--out", "/data/models"]
    environment: *gnmap-env
    volumes:
      - gnmap-data:/data

volumes:
  pgdata:
  gnmap-data:
