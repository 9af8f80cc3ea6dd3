# pose2d service: simulated 2D detector (or, later, YOLO26-pose) + stereo triangulation with covariance.
# Build from the repository root: docker build -f services/pose2d/Dockerfile .
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY requirements.txt .
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/pose2d/ services/pose2d/
CMD ["python", "-m", "services.pose2d"]
