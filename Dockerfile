# One image for every FASM service (docker-compose.yml picks the command). The router runs eclipse/zenoh.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
RUN pip install --no-cache-dir ".[stack]"
# Outputs (recordings, metrics, figures) go to /app/out, a volume in docker-compose.yml.
ENTRYPOINT ["fasm"]
