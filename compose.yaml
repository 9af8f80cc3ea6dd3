# The pipeline as separate containers over one Zenoh router: `docker compose up`.
# Every service is swappable: change its image/command, or its HRC_* environment (backend, endpoints).
# Any Zenoh client can subscribe to hrc/occupancy/** on tcp/<host>:7447 (docs/wire.md).
# Real stereo cameras + YOLO26-pose on a GPU: docker compose -f compose.yaml -f deploy/compose.cameras.yaml up
# (deploy/README.md).
name: hrc

x-service: &service
  restart: unless-stopped
  depends_on:
    zenoh:
      condition: service_healthy
  environment: &env
    HRC_ZENOH_CONNECT: tcp/zenoh:7447
    HRC_ZENOH_LEASE_MS: "1000"
    HRC_LOG_LEVEL: INFO

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "-l", "tcp/0.0.0.0:7447", "--rest-http-port", "8000",
              "--cfg", "transport/link/tx/lease:1000",
              # deploy/zenoh/router.json5: usrpwd authentication + access control (who may put where).
              "-c", "/etc/zenoh/router.json5"]
    volumes:
      # Run `python deploy/gen_credentials.py` first: it writes deploy/secrets/ (never committed).
      - {type: bind, source: ./deploy/zenoh/router.json5, target: /etc/zenoh/router.json5, read_only: true,
         bind: {create_host_path: false}}
      - {type: bind, source: ./deploy/secrets/credentials.txt, target: /etc/zenoh/credentials.txt, read_only: true,
         bind: {create_host_path: false}}
    ports:
      - "7447:7447"
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "-", "http://127.0.0.1:8000/@/local/router"]
      interval: 5s
      timeout: 3s
      retries: 10

  camera:
    <<: *service
    build: {context: ., dockerfile: services/camera/Dockerfile}
    image: hrc/camera:latest
    # Identity for the router's access control; the password comes from the generated env file.
    env_file:
      - {path: deploy/secrets/camera.env, required: false}
    healthcheck:
      # Healthy = this container's liveliness token is on the router (shared/healthcheck.py).
      test: ["CMD", "python", "-m", "shared.healthcheck", "--service", "camera"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    environment:
      <<: *env
      HRC_ZENOH_USER: camera
      HRC_CAMERA_BACKEND: sim          # sim | devices | files
      HRC_CAMERA_RATE_HZ: "25"
      # The simulated cell is built round the robot: the same base pose as the shield's.
      HRC_CAMERA_ROBOT_BASE: ${HRC_ROBOT_BASE:-0 0 0 0 0 0}

  pose2d:
    <<: *service
    build: {context: ., dockerfile: services/pose2d/Dockerfile}
    image: hrc/pose2d:latest
    # Identity for the router's access control; the password comes from the generated env file.
    env_file:
      - {path: deploy/secrets/pose2d.env, required: false}
    healthcheck:
      # Healthy = this container's liveliness token is on the router (shared/healthcheck.py).
      test: ["CMD", "python", "-m", "shared.healthcheck", "--service", "pose2d"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    environment:
      <<: *env
      HRC_ZENOH_USER: pose2d
      HRC_POSE2D_BACKEND: sim          # sim (simulated detector on simulator truth)

  motion:
    <<: *service
    build: {context: ., dockerfile: services/motion/Dockerfile}
    image: hrc/motion:latest
    # Identity for the router's access control; the password comes from the generated env file.
    env_file:
      - {path: deploy/secrets/motion.env, required: false}
    healthcheck:
      # Healthy = this container's liveliness token is on the router (shared/healthcheck.py).
      test: ["CMD", "python", "-m", "shared.healthcheck", "--service", "motion"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    environment:
      <<: *env
      HRC_ZENOH_USER: motion
      HRC_MOTION_V_MAX: "2.0"            # 1.6 reproduces the paper; 2.0 is the deployment default
      HRC_MOTION_PREDICTOR: learned      # or constant_velocity (then HRC_MOTION_MODE: iso13855)
      HRC_MOTION_MODE: conformal
      # tau_mot calibrated on the simulated camera + 2D detector chain (services/motion/chain_calibration.py);
      # with real cameras, calibrate on recordings of your own chain (python -m services.motion.recorded_calibration,
      # README) and point this at the result (mount it). The optional SLU sentinel
      # (models/README.md): HRC_MOTION_SLU_MODEL models/motion_sentinel_j13.pt, HRC_MOTION_SLU_ARTEFACT
      # models/slu_sentinel.pt and this set to models/slu_sentinel_tau_simchain.json
      HRC_MOTION_SLU_TAU: models/slu_mot_tau_simchain.json

  shield:
    <<: *service
    build: {context: ., dockerfile: services/shield/Dockerfile}
    image: hrc/shield:latest
    # Identity for the router's access control; the password comes from the generated env file.
    env_file:
      - {path: deploy/secrets/shield.env, required: false}
    healthcheck:
      # Healthy = this container's liveliness token is on the router (shared/healthcheck.py).
      test: ["CMD", "python", "-m", "shared.healthcheck", "--service", "shield"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    environment:
      <<: *env
      HRC_ZENOH_USER: shield
      # The robot base's pose in the calibration's world frame, 'x y z roll pitch yaw' (m, rad):
      # HRC_ROBOT_BASE in the shell or .env sets it here and for the simulated camera.
      HRC_SHIELD_ROBOT_BASE: ${HRC_ROBOT_BASE:-0 0 0 0 0 0}

  # Live viewer (optional): `docker compose --profile viewer up`, then open ws://<host>:8765 in
  # Foxglove. Record the raw wire instead with `command: ["python", "-m", "services.viewer", "record",
  # "--out", "/out/wire.mcap"]` and a volume on /out.
  viewer:
    <<: *service
    profiles: ["viewer"]
    build: {context: ., dockerfile: services/viewer/Dockerfile}
    image: hrc/viewer:latest
    ports:
      - "8765:8765"
    env_file:
      - {path: deploy/secrets/viewer.env, required: false}
    healthcheck:
      test: ["CMD", "python", "-m", "shared.healthcheck", "--service", "viewer"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    environment:
      <<: *env
      HRC_ZENOH_USER: viewer
      HRC_VIEWER_HOST: 0.0.0.0
