# PickScan image: one image for the Prefect worker and the `pickscan` CLI.
#
#   docker build -f docker/Dockerfile -t pickscan .     (build context = repository root)
#   docker run --rm pickscan --help
#
# Three stages. `deps` installs the locked dependencies into /opt/venv and changes only when
# pyproject.toml or requirements.lock change; `wheel` builds PickScan itself; the runtime stage copies
# the environment and installs the wheel, so a code change rebuilds a layer of a few kilobytes.
# Needs BuildKit (the default builder since Docker Engine 23) for the pip cache mounts.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1

# ---- deps: the locked third-party environment ---------------------------------------------------
FROM base AS deps
# A C compiler for the one dependency that ships no wheel (pyliblzfse); it stays in this stage.
# Debian packages are not version-pinned: bookworm point releases replace old versions.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*
RUN python -m venv "$VIRTUAL_ENV"

# torch first, from the CPU index: from PyPI pip would fetch the multi-GB CUDA build. --no-deps: its
# own dependencies come from PyPI at the locked versions in the next step.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install --no-deps --index-url "$TORCH_INDEX_URL" torch==2.13.0

WORKDIR /src
COPY pyproject.toml requirements.lock ./
# The project's dependencies (read from pyproject.toml) under the lock's exact versions. The lock's
# torch line (`torch==2.13.0+cpu`) is left out because torch is installed above and satisfies
# pyproject's `torch==2.13.0`, and because aarch64 CPU wheels carry no `+cpu` tag.
RUN --mount=type=cache,target=/root/.cache/pip \
    python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
 && grep -v '^torch==' requirements.lock > /tmp/constraints.txt \
 && pip install -c /tmp/constraints.txt -r /tmp/requirements.txt \
 && pip check

# ---- wheel: PickScan itself (pure Python) -----------------------------------------------------
FROM deps AS wheel
COPY flows/ flows/
COPY pickscan_tasks/ pickscan_tasks/
COPY storage/ storage/
RUN pip wheel --no-deps --wheel-dir /wheels .

# ---- runtime ----------------------------------------------------------------------------------
FROM base AS runtime
# Shared libraries open3d 0.20.0 links against (libOpen3D.so: libusb, GL, EGL, X11, udev, idn2);
# nothing draws on a screen, but the loader needs them to import open3d.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
        libusb-1.0-0 libgl1 libegl1 libx11-6 libudev1 libidn2-0 \
 && rm -rf /var/lib/apt/lists/*

# Numeric ids (match them to a host user with --build-arg when bind-mounting host folders).
ARG PICKSCAN_UID=1000
ARG PICKSCAN_GID=1000
RUN groupadd --gid "$PICKSCAN_GID" pickscan \
 && useradd --uid "$PICKSCAN_UID" --gid "$PICKSCAN_GID" --create-home --home-dir /home/pickscan --shell /usr/sbin/nologin pickscan \
 && mkdir -p /data \
 && chown pickscan:pickscan /data

COPY --from=deps /opt/venv /opt/venv
COPY --from=wheel /wheels/ /tmp/wheels/
RUN pip install --no-cache-dir --no-deps --no-index /tmp/wheels/*.whl \
 && rm -rf /tmp/wheels \
 && pip check

ENV PREFECT_SERVER_ANALYTICS_ENABLED=false \
    DO_NOT_TRACK=1 \
    HOME=/home/pickscan \
    PYTHONDONTWRITEBYTECODE=1

USER ${PICKSCAN_UID}:${PICKSCAN_GID}
WORKDIR /data
ENTRYPOINT ["pickscan"]
CMD ["--help"]
