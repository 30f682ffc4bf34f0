# One image for every FASM service (docker-compose.yml picks the command). The router runs eclipse/zenoh.
FROM python:3.11-slim
WORKDIR /app
# Every folder pyproject.toml's package-dir names, and the files its metadata reads; .dockerignore keeps a checkout's
# environments, outputs, caches and certificates out of the build context. tests/test_image.py installs exactly
# this file set as the RUN lines below do and runs `fasm up` from it.
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
COPY evaluation evaluation
COPY tools tools
COPY cli cli
RUN pip install --no-cache-dir ".[stack]"
# numba compiles the kernels once, into the image, instead of in every service at every container start.
RUN fasm precompile
# Outputs (recordings, metrics, figures) go to /app/out, a volume in docker-compose.yml.
ENTRYPOINT ["fasm"]
