# bodyschema: four components and a Zenoh router.
#   docker compose up                 (with a Docker engine)
#   bodyschema up                     (without one: the same services as local processes)
# Every component reads BODYSCHEMA_<SETTING> from its environment; flags in `command` come on top.
# The router requires a user and password and enforces an ACL (deploy/router.json5, made by
# common/access.py): make the credentials first with `bodyschema credentials secrets` (never committed).

x-component: &component
  build: .
  image: bodyschema:latest
  depends_on:
    - router
  environment: &environment
    BODYSCHEMA_CONNECT: tcp/router:7447
    BODYSCHEMA_MODE: client
    BODYSCHEMA_PREFIX: bodyschema/icub
    BODYSCHEMA_ROBOT: urdf  # the rendered arm's nominal model (geometric: thesis, Table 4.1)
    BODYSCHEMA_SETTING: graphical  # SAPIEN + ArUco vision; geometric: Table 4.3 noise on the pose (fast)
    BODYSCHEMA_RUN_ID: run-0
    BODYSCHEMA_SEED: "0"
    BODYSCHEMA_SAMPLES: "50"
    BODYSCHEMA_LOG_LEVEL: INFO
  volumes:
    - bodyschema-data:/data
  restart: on-failure

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/config/router.json5"]
    volumes:
      - ./deploy/router.json5:/config/router.json5:ro
      - ./secrets/router.dictionary:/secrets/router.dictionary:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  estimator:
    <<: *component
    environment:
      <<: *environment
      BODYSCHEMA_USER: estimator
      BODYSCHEMA_PASSWORD_FILE: /run/secrets/estimator
    secrets: [estimator]
    command: ["python", "-m", "components.estimator", "--state-dir", "/data/state"]

  simulator:
    <<: *component
    depends_on:
      - router
      - estimator
    environment:
      <<: *environment
      BODYSCHEMA_USER: simulator
      BODYSCHEMA_PASSWORD_FILE: /run/secrets/simulator
    secrets: [simulator]
    command: ["python", "-m", "components.simulator"]

  vision:
    <<: *component
    environment:
      <<: *environment
      BODYSCHEMA_USER: vision
      BODYSCHEMA_PASSWORD_FILE: /run/secrets/vision
    secrets: [vision]
    command: ["python", "-m", "components.vision"]

  planner:
    <<: *component
    depends_on:
      - router
      - estimator
      - simulator
    environment:
      <<: *environment
      BODYSCHEMA_USER: planner
      BODYSCHEMA_PASSWORD_FILE: /run/secrets/planner
    secrets: [planner]
    command: ["python", "-m", "components.planner", "--method", "ucsal"]

volumes:
  bodyschema-data:

secrets:
  estimator:
    file: ./secrets/estimator.secret
  simulator:
    file: ./secrets/simulator.secret
  vision:
    file: ./secrets/vision.secret
  planner:
    file: ./secrets/planner.secret
