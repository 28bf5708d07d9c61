# memd and two simulated robots on a private network.  memd is the Zenoh router (mutual TLS,
# user/password auth, access control: docker/zenoh/memd.json5); robots are Zenoh clients.
# Before `docker compose -f docker/compose.yaml up`, see docker/README.md:
#   bash docker/make-certs.sh docker/certs memd
#   cp docker/zenoh/users.example.txt docker/zenoh/users.txt   # and change the passwords
#   a trained EGTS checkpoint at runs/models/egts.pt and a bank "fleet" built from it
name: skillmemo-fleet
services:
  memd:
    build: { context: .., dockerfile: docker/memd.Dockerfile }
    command: ["--data", "/var/lib/skillmemo", "--config", "/run/skillmemo/memd.json5"]
    volumes:
      - memd-data:/var/lib/skillmemo
      - ./zenoh/memd.json5:/run/skillmemo/memd.json5:ro
      - ./zenoh/users.txt:/run/skillmemo/users.txt:ro
      - ./certs:/run/skillmemo/certs:ro
    networks: [fleet]
    stop_signal: SIGTERM
    stop_grace_period: 20s
  robot-1:
    build: { context: .., dockerfile: docker/robot.Dockerfile }
    depends_on: [memd]
    command: ["--robot-id", "robot-1", "--ckpt", "/models/egts.pt", "--bank", "fleet", "--split", "comp1",
              "--episodes", "100", "--seed-offset", "0", "--log", "/logs/robot-1.jsonl",
              "--config", "/run/skillmemo/robot.json5"]
    volumes:
      - ./zenoh/robot-1.json5:/run/skillmemo/robot.json5:ro
      - ./certs:/run/skillmemo/certs:ro
      - ../runs/models:/models:ro
      - ../runs/fleet-logs:/logs
    networks: [fleet]
  robot-2:
    build: { context: .., dockerfile: docker/robot.Dockerfile }
    depends_on: [memd]
    command: ["--robot-id", "robot-2", "--ckpt", "/models/egts.pt", "--bank", "fleet", "--split", "comp1",
              "--episodes", "100", "--seed-offset", "100", "--log", "/logs/robot-2.jsonl",
              "--config", "/run/skillmemo/robot.json5"]
    volumes:
      - ./zenoh/robot-2.json5:/run/skillmemo/robot.json5:ro
      - ./certs:/run/skillmemo/certs:ro
      - ../runs/models:/models:ro
      - ../runs/fleet-logs:/logs
    networks: [fleet]
networks:
  fleet:
    internal: true  # no route out: memd and robots only see each other
volumes:
  memd-data: {}
