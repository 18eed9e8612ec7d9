# PrismAD inference service: the shipped tiny model, exported to ONNX at build time and served
# with ONNX Runtime (FastAPI + uvicorn). Build:  docker build -t prismad .
# Run:  docker run -p 8000:8000 prismad      (then GET http://localhost:8000/readyz)
# Kubernetes / KServe manifests: deploy/ (README "Scale out").
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /app
# PyTorch first and pinned (export, and the NeuroNCAP adapter's tensor decoding); pass
# --build-arg TORCH_SPEC=... to choose another build, e.g. a CPU-only wheel from your mirror.
ARG TORCH_SPEC="torch==2.13.0"
RUN pip install "${TORCH_SPEC}"
COPY pyproject.toml README.md ./
COPY prismad ./prismad
COPY export ./export
COPY serving ./serving
COPY benchmarks ./benchmarks
COPY checkpoints ./checkpoints
RUN pip install ".[onnx,serve,redis]" \
 && prismad export --checkpoint checkpoints/tiny/stage3 --out /models/prismad-tiny.onnx

# A numeric non-root user: Kubernetes' runAsNonRoot can only verify a numeric USER
# (deploy/ runs the pods as 10001).
RUN groupadd --system --gid 10001 prismad \
 && useradd --system --uid 10001 --gid 10001 --home-dir /tmp --shell /usr/sbin/nologin prismad
EXPOSE 8000
# Sequence state in a shared Redis for more than one replica: -e PRISMAD_STATE_STORE=redis://...
ENV PRISMAD_MODEL=/models/prismad-tiny.onnx PRISMAD_BACKEND=onnx PRISMAD_HOST=0.0.0.0 \
    PRISMAD_PORT=8000 HOME=/tmp
USER 10001:10001
# Ready = model loaded, batcher alive, state store reachable (GET /readyz); PRISMAD_PORT may be
# changed at run time (KServe runs it on 8080), so the check reads it.
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('PRISMAD_PORT', '8000'), timeout=4)"
CMD ["prismad", "serve"]
