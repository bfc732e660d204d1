# The paper's flooding case study, one container per daemon on its own network.
# Zenoh endpoints are explicit and use the service names (multicast scouting is off).
# The API token comes from FLOTILLA_API_TOKEN (set it in your shell or an .env file).
# Robots take invitations only from an organisation they enrolled with: once up, run for
# each robot `flotilla enrol code USV1` (orgd, port 8000) and give the code to the robot:
# `flotilla enrol join org <code> --url http://localhost:8101` (see the README).

x-daemon: &daemon
  build: .
  image: flotilla:latest
  environment:
    FLOTILLA_API_TOKEN: ${FLOTILLA_API_TOKEN:?set FLOTILLA_API_TOKEN}
  networks: [flood]
  restart: unless-stopped

services:
  org:
    <<: *daemon
    command: >-
      orgd --config examples/flooding/org.toml --data-dir /data
      --api 0.0.0.0:8000 --zenoh-listen tcp/0.0.0.0:7447
    ports: ["8000:8000"]
    volumes: ["org-data:/data"]
  USV1:
    <<: *daemon
    command: >-
      robotd --config examples/flooding/USV1.toml --data-dir /data
      --api 0.0.0.0:8000 --zenoh-listen tcp/0.0.0.0:7447 --zenoh-connect tcp/org:7447
    ports: ["8101:8000"]
    volumes: ["usv1-data:/data"]
    depends_on: [org]
  UAV1:
    <<: *daemon
    command: >-
      robotd --config examples/flooding/UAV1.toml --data-dir /data
      --api 0.0.0.0:8000 --zenoh-listen tcp/0.0.0.0:7447 --zenoh-connect tcp/org:7447
    ports: ["8102:8000"]
    volumes: ["uav1-data:/data"]
    depends_on: [org]
  UAV2:
    <<: *daemon
    command: >-
      robotd --config examples/flooding/UAV2.toml --data-dir /data
      --api 0.0.0.0:8000 --zenoh-listen tcp/0.0.0.0:7447 --zenoh-connect tcp/org:7447
    ports: ["8103:8000"]
    volumes: ["uav2-data:/data"]
    depends_on: [org]

networks:
  flood: {}

volumes:
  org-data: {}
  usv1-data: {}
  uav1-data: {}
  uav2-data: {}
