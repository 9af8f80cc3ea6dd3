# Camera service: simulated stereo scene (default) or two OpenCV devices / video files.
# Build from the repository root: docker build -f services/camera/Dockerfile .
# Real backends: mount the calibration file (and videos / devices) and set HRC_CAMERA_BACKEND,
# HRC_CAMERA_CALIBRATION_FILE, HRC_CAMERA_FILES or HRC_CAMERA_DEVICE_INDICES (pass --device /dev/videoN).
# H3.6M replay: mount the data folder and set HRC_CAMERA_H36M_DIR.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PYTHONPATH=/app PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# The packages this service imports (image-requirements.txt), at the versions requirements.txt pins.
COPY requirements.txt services/camera/image-requirements.txt /tmp/pins/
RUN pip install --no-cache-dir -c /tmp/pins/requirements.txt -r /tmp/pins/image-requirements.txt
COPY shared/ shared/
COPY services/__init__.py services/__init__.py
COPY services/camera/ services/camera/
CMD ["python", "-m", "services.camera"]
