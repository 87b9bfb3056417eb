# bodyschema: four components and a Zenoh router.
#   docker compose up                 (with a Docker engine)
#   bodyschema up                     (without one: the same services as local processes)
# Every component reads BODYSCHEMA_<SETTING> from its environment; flags in `command` come on top.

x-component: &component
  build: .
  image: bodyschema:latest
  depends_on:
    - router
  environment: &environment
    BODYSCHEMA_CONNECT: tcp/router:7447
    BODYSCHEMA_MODE: client
    BODYSCHEMA_PREFIX: bodyschema/icub
    BODYSCHEMA_ROBOT: thesis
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
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
    restart: unless-stopped

  estimator:
    <<: *component
    command: ["python", "-m", "components.estimator", "--state-dir", "/data/state"]

  simulator:
    <<: *component
    depends_on:
      - router
      - estimator
    command: ["python", "-m", "components.simulator", "--setting", "geometric"]

  vision:
    <<: *component
    command: ["python", "-m", "components.vision"]

  planner:
    <<: *component
    depends_on:
      - router
      - estimator
      - simulator
    command: ["python", "-m", "components.planner", "--method", "ucsal"]

volumes:
  bodyschema-data:
