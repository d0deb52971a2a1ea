# zenrl on an actor machine: only simulated actors, each a zenoh client of the router on the head
# machine (the one running deploy/docker-compose.yml). Nothing here listens: actors dial out.
#
#   HEAD=head.example.org [HEAD_PORT=7447] docker compose -f deploy/docker-compose.actors.yml up -d --build \
#       --scale sim_actor=8
#
# The actor runs exactly the command in services/launcher_commands.py, as in docker-compose.yml
# (tests/test_deploy.py checks both). See docs/scale-out.md for the head's port, authentication
# and mTLS; for mTLS, give an override file after this one that sets ZENRL_CONNECT=tls/... and
# mounts the certificates.
version: "3.8"

services:
  # Scaled with `--scale sim_actor=N`: so no container_name and no host ports here.
  sim_actor:
    image: ${ZENRL_IMAGE:-zenrl:latest}
    build:
      context: ..
      dockerfile: Dockerfile
    init: true  # signals reach zenrl, and a stop does not wait out the grace period
    restart: unless-stopped  # and keeps retrying while the head is down or unreachable
    command: ["actor"]
    environment:
      ZENRL_MODE: client
      ZENRL_CONNECT: tcp/${HEAD:?set HEAD to the head machine's host name or address}:${HEAD_PORT:-7447}
      ZENRL_LEASE_MS: "2000"
      # Containers do not share /dev/shm, and every byte goes to another host over TCP anyway.
      ZENRL_SHM: "false"
      ZENRL_ZENOH_CONFIG: /etc/zenrl/zenoh/client.json5
      # zenoh user/password, checked by the head's router when it has a dictionary file
      # (ZENRL_AUTH_DICTIONARY there). Empty: no authentication.
      ZENRL_USER: ${ZENRL_USER:-}
      ZENRL_PASSWORD: ${ZENRL_PASSWORD:-}
      # Names this machine in every actor's id (actor-<label>-<random>), so the API shows which
      # machine serves which job; inside a container the host name is a random container id.
      # Set it to the machine's name: ZENRL_HOST_LABEL=$(hostname) docker compose ... up.
      ZENRL_HOST_LABEL: ${ZENRL_HOST_LABEL:-}
    volumes:
      - ./zenoh/client.json5:/etc/zenrl/zenoh/client.json5:ro
    # Healthy = an established TCP link to port 7447 (0x1D17) on the head, read from the
    # container's own /proc/net/tcp{,6}: the same check as docker-compose.yml's clients.
    healthcheck:
      test: ["CMD", "zenrl", "healthcheck", "client"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
