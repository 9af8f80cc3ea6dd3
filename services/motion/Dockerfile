# Motion service: Algorithm 1, constant-velocity / learned predictor, ISO 13855 / conformal occupancy, SLU_mot.
# Build from the repository root: docker build -f services/motion/Dockerfile .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# The packages this service imports (image-requirements.txt), at the versions requirements.txt pins.
COPY requirements.txt services/motion/image-requirements.txt /tmp/pins/
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -c /tmp/pins/requirements.txt -r /tmp/pins/image-requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/motion/ services/motion/
COPY models/ models/
CMD ["python", "-m", "services.motion"]
