# One image for the tile server and the vehicle client (CPU only).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY contract contract
COPY server server
COPY client client
COPY model model
COPY sim sim
COPY evaluation evaluation
COPY examples examples
# Point PIP_EXTRA_INDEX_URL at a CPU-only torch index to keep the image small (see docs/operations.md).
ARG PIP_EXTRA_INDEX_URL=""
# The scaleout extra (psycopg, obstore) lets the same image run --backend s3 (docs/deployment.md).
RUN pip install --no-cache-dir ".[scaleout]"
EXPOSE 8080
CMD ["nmp-server", "--store", "/data/store", "--host", "0.0.0.0", "--port", "8080"]
