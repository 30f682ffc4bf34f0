# FASM in containers. A profile chooses the plant; the simulator and the UR gateway are never in the same one:
#
#   docker compose --profile sim up   the simulated stack: MuJoCo sim in lockstep, as `fasm up SCENARIO`
#   docker compose --profile ur up    a real UR5: the gateway, the controller on the wall clock, as
#                                     `fasm up SCENARIO --plant ur --robot-ip $FASM_ROBOT_IP`; the gateway starts
#                                     with --dry-run (state streams, commands are logged, nothing moves)
#
# Plain `docker compose up` selects no service (Compose stops with "no service selected"): the file never guesses
# between a simulated and a real arm. Setting COMPOSE_PROFILES=sim (or ur) in the environment chooses as well.
# Each profile has its own router and services, and only one runs at a time (both routers publish port 7447);
# tests/test_compose.py checks that, the file against the Compose Specification's schema, and that the commands are
# the ones `fasm up` runs, given the scenario by name instead of `fasm up`'s run file (and with a UR the caps that
# file holds as flags).
#
# The routers are zenohd with the JSON5 files `fasm router` reads. The sim profile logs every service in with its
# own user and password (services/router/credentials.txt) on the containers' network, and publishes the router on
# the host's loopback only. The ur profile is a cell: mutual TLS, each service's identity the common name of its
# client certificate, no passwords; put the cell's certificates in ./certs first (docs/SECURITY.md, "TLS on the
# cell network"): ca.pem, router.pem (with the name cell-router and the host's own), router-key.pem, and NAME.pem,
# NAME-key.pem for recorder, observer, controller, gateway and perception.
# FASM_SCENARIO chooses the scenario (default exp1-large-fast); outputs land in ./out/compose. depends_on starts a
# router first but does not wait for it to listen: each service waits up to FASM_ZENOH_CONNECT_TIMEOUT_S for it.
x-fasm: &fasm
  build: .
  image: fasm:latest
  volumes: ["./out:/app/out"]
  restart: "no"

x-sim: &sim
  profiles: ["sim"]
  depends_on: [router]

# The ur profile's services connect over TLS with the client certificate of their identity (see cell-router).
x-ur: &ur
  profiles: ["ur"]
  depends_on: [cell-router]
  volumes: ["./out:/app/out", "./certs:/certs:ro"]

services:
  # --- profile sim: the simulated stack ----------------------------------------------------------------------
  router:
    image: eclipse/zenoh:1.10.2
    profiles: ["sim"]
    # router.json5 listens on loopback; inside its container the router listens on the containers' network.
    command: ["-c", "/etc/zenoh/router.json5",
              "--cfg", "transport/auth/usrpwd/dictionary_file:\"/etc/zenoh/credentials.txt\"",
              "--cfg", "listen/endpoints:[\"tcp/0.0.0.0:7447\"]"]
    volumes: ["./services/router:/etc/zenoh:ro"]
    ports: ["127.0.0.1:7447:7447"]

  recorder:
    <<: [*sim, *fasm]
    command: ["recorder", "${FASM_SCENARIO:-exp1-large-fast}", "--out", "out/compose"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_USER: recorder
      FASM_ZENOH_PASSWORD: ${FASM_RECORDER_PASSWORD:-fasm-recorder-secret}

  observer:
    <<: [*sim, *fasm]
    command: ["observer", "${FASM_SCENARIO:-exp1-large-fast}"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_USER: observer
      FASM_ZENOH_PASSWORD: ${FASM_OBSERVER_PASSWORD:-fasm-observer-secret}

  controller:
    <<: [*sim, *fasm]
    command: ["controller", "${FASM_SCENARIO:-exp1-large-fast}", "--lockstep"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_USER: controller
      FASM_ZENOH_PASSWORD: ${FASM_CONTROLLER_PASSWORD:-fasm-controller-secret}

  sim:
    <<: [*sim, *fasm]
    command: ["sim", "${FASM_SCENARIO:-exp1-large-fast}", "--lockstep", "--wait-for", "controller,observer,recorder"]
    environment:
      FASM_ZENOH_CONNECT: tcp/router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_USER: sim
      FASM_ZENOH_PASSWORD: ${FASM_SIM_PASSWORD:-fasm-sim-secret}

  # --- profile ur: a real UR5 in a cell, over mutual TLS -------------------------------------------------------
  cell-router:
    image: eclipse/zenoh:1.10.2
    profiles: ["ur"]
    # router-tls.json5 listens on tls/0.0.0.0:7447; published on every interface for the cell's other hosts
    # (a tracker with a `perception` certificate, an operator), who connect to tls/THIS_HOST:7447.
    command: ["-c", "/etc/zenoh/router-tls.json5",
              "--cfg", "transport/link/tls/root_ca_certificate:\"/certs/ca.pem\"",
              "--cfg", "transport/link/tls/listen_certificate:\"/certs/router.pem\"",
              "--cfg", "transport/link/tls/listen_private_key:\"/certs/router-key.pem\""]
    volumes: ["./services/router:/etc/zenoh:ro", "./certs:/certs:ro"]
    ports: ["7447:7447"]

  cell-recorder:
    <<: [*ur, *fasm]
    command: ["recorder", "${FASM_SCENARIO:-exp1-large-fast}", "--out", "out/compose"]
    environment:
      FASM_ZENOH_CONNECT: tls/cell-router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_TLS_CA: /certs/ca.pem
      FASM_ZENOH_TLS_CERT: /certs/recorder.pem
      FASM_ZENOH_TLS_KEY: /certs/recorder-key.pem

  cell-observer:
    <<: [*ur, *fasm]
    # A real arm runs on the host clock: the observer checks each sensor's clock against its own.
    command: ["observer", "${FASM_SCENARIO:-exp1-large-fast}", "--clock", "host"]
    environment:
      FASM_ZENOH_CONNECT: tls/cell-router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_TLS_CA: /certs/ca.pem
      FASM_ZENOH_TLS_CERT: /certs/observer.pem
      FASM_ZENOH_TLS_KEY: /certs/observer-key.pem

  cell-controller:
    <<: [*ur, *fasm]
    # A robot cannot wait for the controller: with the UR the controller runs on the wall clock.
    # The QP plans with the acceleration and speed the gateway drives speedJ with: one variable each for both
    # (FASM_ACCEL_LIMIT_RAD_S2, FASM_MAX_SPEED_RAD_S; the defaults are the gateway's, set them to your cell's
    # [limits]), as `fasm up --plant ur` gives both one value in its run file's [caps]; the gateway refuses a
    # controller whose caps differ from its own.
    command: ["controller", "${FASM_SCENARIO:-exp1-large-fast}", "--realtime",
              "--accel-limit-rad-s2", "${FASM_ACCEL_LIMIT_RAD_S2:-1.4}", "--max-speed-rad-s", "${FASM_MAX_SPEED_RAD_S:-0.6}"]
    cap_add: [SYS_NICE]
    environment:
      FASM_ZENOH_CONNECT: tls/cell-router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_TLS_CA: /certs/ca.pem
      FASM_ZENOH_TLS_CERT: /certs/controller.pem
      FASM_ZENOH_TLS_KEY: /certs/controller-key.pem
      FASM_RT_PRIORITY: ${FASM_RT_PRIORITY:-0}

  ur-gateway:
    <<: [*ur, *fasm]
    # --dry-run last, as the bring-up of docs/REAL_CELL.md starts: remove it to let the controller move the arm.
    command: ["ur-gateway", "${FASM_SCENARIO:-exp1-large-fast}", "--robot-ip", "${FASM_ROBOT_IP:-192.168.1.10}",
              "--accel-limit-rad-s2", "${FASM_ACCEL_LIMIT_RAD_S2:-1.4}", "--max-speed-rad-s", "${FASM_MAX_SPEED_RAD_S:-0.6}",
              "--dry-run"]
    # SCHED_FIFO for the gateway's threads when FASM_RT_PRIORITY is set (1-99); the capability permits it
    cap_add: [SYS_NICE]
    environment:
      FASM_ZENOH_CONNECT: tls/cell-router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_TLS_CA: /certs/ca.pem
      FASM_ZENOH_TLS_CERT: /certs/gateway.pem
      FASM_ZENOH_TLS_KEY: /certs/gateway-key.pem
      FASM_RT_PRIORITY: ${FASM_RT_PRIORITY:-0}

  cell-obstacles:
    <<: [*ur, *fasm]
    # Phantom obstacles: the scenario's obstacles played as measurements on the host clock (docs/PERCEPTION.md).
    # Remove this service when a tracker of your own (identity perception) puts the measurements.
    command: ["obstacles", "${FASM_SCENARIO:-exp1-large-fast}", "--clock-offset-s", "0.0"]
    environment:
      FASM_ZENOH_CONNECT: tls/cell-router:7447
      FASM_ZENOH_CONNECT_TIMEOUT_S: "30"
      FASM_ZENOH_TLS_CA: /certs/ca.pem
      FASM_ZENOH_TLS_CERT: /certs/perception.pem
      FASM_ZENOH_TLS_KEY: /certs/perception-key.pem
