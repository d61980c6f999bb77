# ResWorld Serve: the runtime image.
#   build:   docker build -t resworld-serve .
#   run:     docker run -p 8000:8000 resworld-serve
#            docker run -e RESWORLD_PORT=9000 -e RESWORLD_MAX_BATCH_SIZE=4 -p 9000:9000 resworld-serve
# The service reads its settings from RESWORLD_* variables: CMD passes no flags, so the
# ENV line below and `docker run -e` decide, and the health check asks RESWORLD_PORT.
# The image serves the shipped model as it is exported in the repository
# (weights/tiny-export, checked against a fresh export of weights/tiny.safetensors by the
# tests), so building it needs no torch: onnxruntime, FastAPI and the Redis/Valkey store
# client only. Another export (inside the build context; .dockerignore leaves out artifacts/):
#   docker build --build-arg MODEL_DIR=weights/mine-export .
# deploy/k8s runs this image (docs/deploy.md).

FROM python:3.11-slim AS runtime
WORKDIR /app
# the packages `resworld serve` imports, whole: the conventions, the torch-free runtime,
# the service and the command line (tests/deploy/test_dockerfile.py checks the closure)
COPY pyproject.toml README.md ./
COPY resworld resworld
COPY resworld_runtime resworld_runtime
COPY service service
COPY resworld_cli resworld_cli
RUN pip install --no-cache-dir '.[serve]' \
 && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
 && useradd --create-home --uid 10001 resworld
ARG MODEL_DIR=weights/tiny-export
COPY --chown=resworld:resworld ${MODEL_DIR} /model
# numeric, so Kubernetes can check runAsNonRoot without a runAsUser
USER 10001:10001
ENV RESWORLD_MODEL_DIR=/model RESWORLD_HOST=0.0.0.0 RESWORLD_PORT=8000
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
  CMD python -c "import os, sys, urllib.request; url = 'http://127.0.0.1:' + os.environ.get('RESWORLD_PORT', '8000') + '/readyz'; sys.exit(0 if urllib.request.urlopen(url, timeout=4).status == 200 else 1)"
CMD ["resworld", "serve"]
