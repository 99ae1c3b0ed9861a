# corridor: one image for the simulator, the companion and the SITL runner.
#   docker build -f docker/Dockerfile -t corridor .
#   docker run --rm -v "$PWD/runs:/app/runs" corridor sitl missions/reference.toml --out runs/reference
# Two stages: the first installs the project into a virtual environment, the second
# holds only that environment, trimmed by docker/slim.py (no pip, no viewer binary, no
# C headers, no unused MAVLink dialects), and runs as an unprivileged user (uid 1000:
# the folder mounted on /app/runs must be writable by it).

FROM python:3.11-slim AS build
RUN python3 -m venv /opt/corridor
WORKDIR /src
COPY pyproject.toml README.md ./
COPY companion ./companion
COPY sim ./sim
COPY docker/slim.py /tmp/slim.py
RUN /opt/corridor/bin/pip install --no-cache-dir --disable-pip-version-check . \
 && /opt/corridor/bin/pip uninstall --yes --quiet pip setuptools \
 && python3 /tmp/slim.py /opt/corridor \
 && find /opt/corridor -name '__pycache__' -prune -exec rm -rf {} + \
 && /opt/corridor/bin/python -m compileall -q /opt/corridor/lib

FROM python:3.11-slim
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin corridor
COPY --from=build /opt/corridor /opt/corridor
WORKDIR /app
COPY missions ./missions
ENV PATH=/opt/corridor/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    CORRIDOR_CACHE=/home/corridor/.cache/corridor \
    NUMBA_CACHE_DIR=/home/corridor/.cache/corridor/numba
USER corridor
ENTRYPOINT ["corridor"]
CMD ["sitl", "missions/reference.toml", "--out", "runs/reference"]
