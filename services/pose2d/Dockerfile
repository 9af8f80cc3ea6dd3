# pose2d service, simulated 2D detector + stereo triangulation with covariance (YOLO26-pose: Dockerfile.yolo).
# Build from the repository root: docker build -f services/pose2d/Dockerfile .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# The packages this service imports (image-requirements.txt), at the versions requirements.txt pins.
COPY requirements.txt services/pose2d/image-requirements.txt /tmp/pins/
RUN pip install --no-cache-dir -c /tmp/pins/requirements.txt -r /tmp/pins/image-requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/pose2d/ services/pose2d/
# The simulated detector's uncertainty artefact (cross_view calibrate starts from it, artefact uses it).
COPY models/pose2d_uncertainty_sim.json models/pose2d_uncertainty_sim.json
CMD ["python", "-m", "services.pose2d"]
