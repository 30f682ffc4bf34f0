# The simulated stack: `docker compose up`. The router is zenohd with the same JSON5 configuration that
# `fasm router` reads; every FASM service runs from one image, in client mode behind the router, with its own
# identity. Swap `sim` for `ur-gateway` (profile "ur") to drive a real UR5: no other service changes.
# Outputs land in ./out/compose (recording.rrd, metrics.json, figures).
x-fasm: &fasm
  build: .
  image: fasm:latest
  depends_on: [router]
  volumes: ["./out:/app/out"]
  restart: "no"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5", "--cfg", "transport/auth/usrpwd/dictionary_file:\"/etc/zenoh/credentials.txt\""]
    volumes: ["./services/router:/etc/zenoh:ro"]
    ports: ["7447:7447"]

  recorder:
    <<: *fasm
    command: ["recorder", "exp1-large-fast", "--out", "out/compose"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_USER: recorder
      FASM_ZENOH_PASSWORD: ${FASM_RECORDER_PASSWORD:-fasm-recorder-secret}

  observer:
    <<: *fasm
    command: ["observer", "exp1-large-fast"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_USER: observer
      FASM_ZENOH_PASSWORD: ${FASM_OBSERVER_PASSWORD:-fasm-observer-secret}

  controller:
    <<: *fasm
    command: ["controller", "exp1-large-fast", "--lockstep"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_USER: controller
      FASM_ZENOH_PASSWORD: ${FASM_CONTROLLER_PASSWORD:-fasm-controller-secret}

  sim:
    <<: *fasm
    command: ["sim", "exp1-large-fast", "--lockstep", "--wait-for", "controller,observer,recorder"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_USER: plant
      FASM_ZENOH_PASSWORD: ${FASM_PLANT_PASSWORD:-fasm-plant-secret}

  ur-gateway:
    <<: *fasm
    profiles: ["ur"]
    command: ["ur-gateway", "--robot-ip", "${FASM_ROBOT_IP:-192.168.1.10}", "--dry-run"]
    # SCHED_FIFO for the gateway's threads when FASM_RT_PRIORITY is set (1-99); the capability permits it
    cap_add: [SYS_NICE]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_USER: plant
      FASM_ZENOH_PASSWORD: ${FASM_PLANT_PASSWORD:-fasm-plant-secret}
      FASM_RT_PRIORITY: ${FASM_RT_PRIORITY:-0}
