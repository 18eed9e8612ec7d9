# PrismAD inference service: the shipped tiny model, exported to ONNX at build time and served
# with ONNX Runtime (FastAPI + uvicorn). Build:  docker build -t prismad .
# Run:  docker run -p 8000:8000 prismad      (then GET http://localhost:8000/readyz)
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
RUN pip install ".[onnx,serve]" \
 && prismad export --checkpoint checkpoints/tiny/stage3 --out /models/prismad-tiny.onnx

EXPOSE 8000
ENV PRISMAD_MODEL=/models/prismad-tiny.onnx PRISMAD_BACKEND=onnx PRISMAD_HOST=0.0.0.0
USER nobody
CMD ["prismad", "serve"]
