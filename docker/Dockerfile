# GNMap pipeline worker image: ONNX Runtime inference, no torch; the review page built in.
# Build from the repository root:  docker build -f docker/Dockerfile -t gnmap-worker .

# Stage 1: the review page of `gnmap view` (web/), bundled by esbuild from the npm lock.
FROM node:20-bookworm-slim AS web
WORKDIR /web
COPY web/package.json web/package-lock.json web/build.mjs ./
COPY web/src ./src
RUN npm ci --no-audit --no-fund --ignore-scripts && npm run build

# Stage 2: the pipeline.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    ORT_DISABLE_TELEMETRY=1 \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    DO_NOT_TRACK=1 \
    OTEL_SDK_DISABLED=true \
    PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT=false \
    GNMAP_DATA_DIR=/data \
    GNMAP_WEB_DIR=/app/web/dist

RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 gnmap \
    && mkdir -p /data && chown gnmap /data

WORKDIR /app
COPY pyproject.toml README.md constraints.txt ./
COPY docker/requirements-worker.lock ./docker/
COPY pipeline ./pipeline
COPY models ./models
COPY flows ./flows
COPY service ./service
COPY db ./db
COPY review ./review
COPY runtime ./runtime
COPY bench ./bench
COPY cli ./cli
COPY --from=web /web/dist ./web/dist
# Base dependencies + postgres only (the production path runs the shipped model on ONNX Runtime), at
# the exact, hash-checked versions of the lock; then the project, built by the locked setuptools.
RUN pip install --no-cache-dir --require-hashes --no-deps -r docker/requirements-worker.lock \
    && pip install --no-cache-dir --no-deps --no-build-isolation . \
    && pip check

USER gnmap
VOLUME ["/data"]
ENTRYPOINT ["gnmap"]
CMD ["rebuild"]
