# One image for every bodyschema component; compose.yaml picks the component by its command.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY common ./common
COPY components ./components
COPY bodyschema ./bodyschema
RUN pip install --no-cache-dir .
# The estimator's checkpoints and the results live on the mounted volume.
VOLUME ["/data"]
CMD ["python", "-m", "bodyschema.cli", "--help"]
