# Viewer: the wire as a Foxglove scene on ws://:8765 (no torch: it only decodes and draws).
# Build from the repository root: docker build -f services/viewer/Dockerfile .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# The packages this service imports (image-requirements.txt), at the versions requirements.txt pins.
COPY requirements.txt services/viewer/image-requirements.txt /tmp/pins/
RUN pip install --no-cache-dir -c /tmp/pins/requirements.txt -r /tmp/pins/image-requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/viewer/ services/viewer/
EXPOSE 8765
CMD ["python", "-m", "services.viewer"]
