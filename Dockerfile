# One image for every FASM service (docker-compose.yml picks the command). The router runs eclipse/zenoh.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared shared
COPY services services
RUN pip install --no-cache-dir ".[stack]"
# numba compiles the controller's kernels once, into the image, instead of at every container start.
RUN python -c "from fasm.controller.mpc import compile_kernels; compile_kernels()"
# Outputs (recordings, metrics, figures) go to /app/out, a volume in docker-compose.yml.
ENTRYPOINT ["fasm"]
