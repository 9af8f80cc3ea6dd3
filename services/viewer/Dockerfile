# Viewer: the wire as a Foxglove scene on ws://:8765 (no torch: it only decodes and draws).
# Build from the repository root: docker build -f services/viewer/Dockerfile .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY requirements.txt .
RUN grep -v '^torch' requirements.txt > /tmp/req.txt \
 && pip install --no-cache-dir -r /tmp/req.txt foxglove-sdk==0.30.3 mcap==1.6.0
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/viewer/ services/viewer/
EXPOSE 8765
CMD ["python", "-m", "services.viewer"]
