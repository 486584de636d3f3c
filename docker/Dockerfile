# SAP-CoPE image: every process of the system (router, sim, edge, central,
# bridge) and the one-command demo. CPU only: the torch detector extra is not
# installed (the simulated detector needs no torch).
#
#   docker build -f docker/Dockerfile -t sapcope:latest .
#   docker run --rm sapcope:latest demo --scenario 6p --out /tmp/run   # everything in one container
#   docker compose -f docker/docker-compose.yml up                     # one container per process
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RUST_LOG=warn

# libglib2.0-0: needed by some opencv-python-headless wheels
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --create-home --uid 10001 sapcope \
    && mkdir /runs && chown sapcope:sapcope /runs

WORKDIR /opt/sapcope
# dependencies first (cached while only the sources change)
COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY edge_node ./edge_node
COPY central_layer ./central_layer
COPY app_layer ./app_layer
COPY sim ./sim
COPY bench ./bench
COPY sapcope ./sapcope
COPY recorder ./recorder
COPY deploy ./deploy
# viz: `sapcope record|replay|view|render` (mcap, foxglove-sdk); onnx, lidar: a real edge node's
# ONNX Runtime detector and live Velodyne input (torch stays out of the image: use the onnx backend)
RUN pip install ".[serial,viz,onnx,lidar]"
# numba's machine code for the pose / tracking kernels, compiled at build time
# into a cache the runtime user can read (and refresh)
ENV NUMBA_CACHE_DIR=/opt/sapcope/numba_cache
RUN python -m sapcope.warmup && chown -R sapcope:sapcope /opt/sapcope/numba_cache

USER sapcope
# `sapcope router` listens here
EXPOSE 7447
ENTRYPOINT ["sapcope"]
CMD ["--help"]
