# Real stereo cameras and YOLO26-pose on an NVIDIA GPU, over compose.yaml:
#   docker compose -f compose.yaml -f deploy/compose.cameras.yaml up
# Site files, in deploy/site/ (git-ignored; deploy/README.md says how to make each):
#   stereo.yaml         the rig's calibration (python -m services.camera.calibrate ... --world board:K)
#   yolo26n-pose.pt     the YOLO26-pose checkpoint (mounted: the container never downloads it)
#   slu_mot_tau.json    tau_mot calibrated on recordings of this chain (python -m services.motion.recorded_calibration)
# Until slu_mot_tau.json exists the motion service refuses to start and the shield says STOP: an OOD threshold
# from another chain must not gate this one. Record the in-distribution sessions it needs with the pipeline up:
#   docker compose -f compose.yaml -f deploy/compose.cameras.yaml --profile viewer run --rm viewer \
#     python -m services.viewer record --record-keys 'hrc/pose/**' --out /site/id1.mcap
# The host needs the NVIDIA container toolkit for the pose2d GPU reservation.
x-site: &site
  type: bind
  source: ./deploy/site
  target: /site
  read_only: true
  bind: {create_host_path: false}

services:
  camera:
    environment:
      HRC_CAMERA_BACKEND: devices
      HRC_CAMERA_CALIBRATION_FILE: /site/stereo.yaml
      # Inside the container the two cameras are /dev/video0 and /dev/video1 (calibration order).
      HRC_CAMERA_DEVICE_INDICES: "0,1"
    devices:
      - "${HRC_CAM0_DEVICE:-/dev/video0}:/dev/video0"
      - "${HRC_CAM1_DEVICE:-/dev/video2}:/dev/video1"
    volumes: [*site]

  pose2d:
    build: {context: ., dockerfile: services/pose2d/Dockerfile.yolo}
    image: hrc/pose2d-yolo:latest
    environment:
      HRC_POSE2D_BACKEND: yolo
      HRC_POSE2D_WEIGHTS: /site/yolo26n-pose.pt
      HRC_POSE2D_DEVICE: cuda:0
      # No simulator truth to calibrate against: the detector's sigma with no cross-view correlation, or
      # 'artefact' with HRC_POSE2D_UNCERTAINTY_PATH=/site/<artefact calibrated for this detector>.json.
      HRC_POSE2D_CROSS_VIEW: fixed
    volumes: [*site]
    deploy:
      resources:
        reservations:
          devices:
            - {driver: nvidia, count: 1, capabilities: [gpu]}

  motion:
    environment:
      HRC_MOTION_SLU_TAU: /site/slu_mot_tau.json
    volumes: [*site]

  viewer:
    volumes:
      - {type: bind, source: ./deploy/site, target: /site, bind: {create_host_path: false}}
