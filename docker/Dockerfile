# corridor: one image for the simulator, the companion and the SITL runner.
#   docker build -f docker/Dockerfile -t corridor .
#   docker run --rm -v "$PWD/runs:/app/runs" corridor sitl missions/reference.toml --out runs/reference
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY companion ./companion
COPY sim ./sim
COPY missions ./missions
RUN pip install --no-cache-dir .
ENTRYPOINT ["corridor"]
CMD ["sitl", "missions/reference.toml", "--out", "runs/reference"]
