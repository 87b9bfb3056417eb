# One image for every bodyschema component; compose.yaml picks the component by its command. It runs the
# rendered system: the renderer's system packages come from the same script as this machine's set-up.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY scripts/renderer-packages.sh ./scripts/
RUN ./scripts/renderer-packages.sh && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md ./
COPY common ./common
COPY components ./components
COPY bodyschema ./bodyschema
# SAPIEN pulls the GUI build of OpenCV: the headless one again (as scripts/setup-graphical.sh does).
RUN pip install --no-cache-dir ".[graphical]" \
    && pip uninstall -y opencv-python \
    && pip install --no-cache-dir --no-deps --force-reinstall opencv-python-headless \
    && python -c "import sapien, cv2; cv2.aruco.DICT_4X4_50"
# The estimator's checkpoints and the results live on the mounted volume.
VOLUME ["/data"]
CMD ["python", "-m", "bodyschema.cli", "--help"]
