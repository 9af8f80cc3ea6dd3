# Shield service: failsafe verification of the simulated Franka Panda against human occupancy.
# Build from the repository root: docker build -f services/shield/Dockerfile .
# Only the runtime packages the shield imports (numpy, pydantic, Zenoh, msgpack), pinned from
# requirements.txt, so the image does not carry torch / OpenCV.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY requirements.txt .
RUN grep -E '^(eclipse-zenoh|msgpack|pydantic|pydantic-settings|numpy)==' requirements.txt > /tmp/req-shield.txt \
    && pip install --no-cache-dir -r /tmp/req-shield.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/shield/ services/shield/
CMD ["python", "-m", "services.shield"]
