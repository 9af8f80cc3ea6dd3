# The pipeline as separate containers over one Zenoh router: `docker compose up`.
# Every service is swappable: change its image/command, or its HRC_* environment (backend, endpoints).
# Any Zenoh client can subscribe to hrc/occupancy/** on tcp/<host>:7447 (docs/wire.md).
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
              "--cfg", "transport/link/tx/lease:1000"]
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
    environment:
      <<: *env
      HRC_CAMERA_BACKEND: sim          # sim | devices | files
      HRC_CAMERA_RATE_HZ: "25"

  pose2d:
    <<: *service
    build: {context: ., dockerfile: services/pose2d/Dockerfile}
    image: hrc/pose2d:latest
    environment:
      <<: *env
      HRC_POSE2D_BACKEND: sim          # sim (simulated detector on simulator truth)

  motion:
    <<: *service
    build: {context: ., dockerfile: services/motion/Dockerfile}
    image: hrc/motion:latest
    environment:
      <<: *env
      HRC_MOTION_V_MAX: "1.6"

  shield:
    <<: *service
    build: {context: ., dockerfile: services/shield/Dockerfile}
    image: hrc/shield:latest
    environment:
      <<: *env
