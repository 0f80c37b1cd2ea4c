# flexrig: the live dashboard on the embedded emulated rig.
#   docker build -t flexrig .
#   docker run -p 8000:8000 -p 8080:8080 -e FLEXRIG_TOKEN=<secret> flexrig
# Bound to 0.0.0.0, the server requires a token for every mutating request and for the
# WebSocket; without FLEXRIG_TOKEN it generates one and prints it at start.
# tests/test_dockerfile.py runs the install steps below (the lines between the
# "install steps" markers) in a clean virtual environment, so they cannot rot.

# --- the dashboard's front-end packages (no Node.js in the final image)
FROM node:20-slim AS web
WORKDIR /app/web
COPY web/package.json web/package-lock.json ./
# install steps (web)
RUN npm ci --omit=dev --no-audit --no-fund
# end install steps (web)

# --- the service
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN useradd --create-home --uid 10001 flexrig
WORKDIR /app
COPY pyproject.toml README.md ./
COPY estimator_core ./estimator_core
COPY rig_emulator ./rig_emulator
COPY server ./server
COPY web ./web
COPY --from=web /app/web/node_modules ./web/node_modules
# install steps (python)
RUN python -m pip install --upgrade pip && python -m pip install -e .
# end install steps (python)
# the numba cache and the modal bases (.numba_cache/, .setup_cache/ beside the packages) must
# be writable by the service user
RUN mkdir -p /app/.numba_cache /app/.setup_cache && chown -R flexrig:flexrig /app
USER flexrig
EXPOSE 8000 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=300s \
    CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/health').status != 200)"
CMD ["flexrig", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080"]
