# licm-swarm: one image for every role (world / router, agent, supervisor); the role is the command.
#
#   docker build -t licm-swarm .
#   docker run --rm licm-swarm sim --shape triangle --no-plots --out /tmp/run
#   docker compose up --abort-on-container-exit --exit-code-from supervisor   # see docker-compose.yml
#
# The package is installed from the build context exactly as `pip install .` (not editable); the
# test tests/e2e/test_compose.py runs the same install into a fresh venv, without a Docker engine.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib

# the build context minus .dockerignore; removed after the install (the image keeps site-packages)
COPY . /tmp/licm-swarm-src
RUN pip install /tmp/licm-swarm-src \
    && rm -rf /tmp/licm-swarm-src \
    && useradd --create-home --uid 1000 --user-group licm \
    && mkdir -p /runs \
    && chown licm:licm /runs

USER licm
WORKDIR /home/licm

# the Zenoh router's port when the container is the world (--mode router) or `licm-swarm router`
EXPOSE 7447

# the install is intact and the Zenoh native module loads (docker-compose.yml adds a stronger
# check for the world: its router port accepts connections)
HEALTHCHECK --interval=30s --timeout=10s --start-period=5s --retries=3 \
    CMD ["python", "-c", "import licm_swarm.cli, zenoh"]

# exec form: the role's Python process is PID 1 (see the note on SIGTERM in docker-compose.yml)
ENTRYPOINT ["licm-swarm"]
CMD ["--help"]
