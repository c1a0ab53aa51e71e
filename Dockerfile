# The same service `make serve` runs, as a container: CPU only, shipped checkpoint, data under /data.
FROM python:3.11-slim-bookworm

RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY requirements.lock pyproject.toml README.md ./
# torch==2.13.0 from the CPU wheel index: the default index would pull a multi-GB CUDA build.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.lock
COPY prfusion_cli.py ./
COPY sensordata ./sensordata
COPY model ./model
COPY index ./index
COPY service ./service
COPY client ./client
COPY tools ./tools
COPY synth ./synth
COPY evaluation ./evaluation
RUN pip install --no-cache-dir --no-deps -e . \
 && prfusion export onnx --out /app/onnx \
 && useradd --system --uid 10001 --home-dir /data prfusion \
 && mkdir -p /data && chown prfusion /data

USER prfusion
# Two-sensor queries run on the served checkpoint's onnxruntime graph, exported above (README § "Threads").
# With another PRFUSION_CHECKPOINT, export that one and point PRFUSION_ONNX_DIR at it, or set it empty (torch).
ENV PRFUSION_DATA_DIR=/data \
    PRFUSION_ONNX_DIR=/app/onnx \
    OMP_NUM_THREADS=2
VOLUME ["/data"]
EXPOSE 8000
# Binding 0.0.0.0 requires PRFUSION_API_KEYS (or PRFUSION_KEYS_FILE): the server refuses otherwise.
CMD ["prfusion", "serve", "--host", "0.0.0.0", "--port", "8000"]
