# Two images from one source tree (CPU only): `--target server` (the tile service, no torch) and
# `--target vehicle` (the client and the frozen model). docker-compose.yml builds both.
FROM python:3.11-slim AS source
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
# Every package folder is copied (setuptools maps them all into nmp.*); each image installs only its extra's
# dependencies, so the server image has no torch, matplotlib, scipy or scikit-image.
COPY contract contract
COPY maps maps
COPY model model
COPY client client
COPY server server
COPY sim sim
COPY evaluation evaluation
COPY training training
COPY interop interop

FROM source AS server
# The scaleout extra (psycopg, obstore) lets the same image run --backend s3 (docs/deployment.md).
RUN pip install --no-cache-dir ".[server,scaleout]"
EXPOSE 8080
CMD ["nmp-server", "--store", "/data/store", "--host", "0.0.0.0", "--port", "8080"]

FROM source AS vehicle
# Point PIP_EXTRA_INDEX_URL at a CPU-only torch index to keep the image small (see docs/operations.md).
ARG PIP_EXTRA_INDEX_URL=""
RUN pip install --no-cache-dir ".[client]"
COPY examples examples
CMD ["nmp-client", "--help"]
