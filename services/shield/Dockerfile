# Shield service: failsafe verification of the simulated Franka Panda against human occupancy.
# Build from the repository root: docker build -f services/shield/Dockerfile .
# Only numpy, pydantic, Zenoh and msgpack: the image carries no torch, scipy or OpenCV.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# The packages this service imports (image-requirements.txt), at the versions requirements.txt pins.
COPY requirements.txt services/shield/image-requirements.txt /tmp/pins/
RUN pip install --no-cache-dir -c /tmp/pins/requirements.txt -r /tmp/pins/image-requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/shield/ services/shield/
CMD ["python", "-m", "services.shield"]
