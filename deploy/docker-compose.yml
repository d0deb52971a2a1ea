# zenrl on one host: a zenoh router, the API (dashboard + job store), the learner, the evaluator and
# any number of simulated actors, all from one image (../Dockerfile).
#
#   ZENRL_API_TOKEN=$(openssl rand -hex 16) docker compose -f deploy/docker-compose.yml up --build \
#       --scale sim_actor=4
#
# Every service runs exactly the command in services/launcher_commands.py (the image's ENTRYPOINT
# is `zenrl`; `command` is the rest), which tests/test_deploy.py checks. See deploy/README.md for
# actors on other hosts and for authentication / mTLS.
version: "3.8"

# One image for all services. Building it per service costs nothing after the first: the layers
# are cached.
x-zenrl: &zenrl
  image: ${ZENRL_IMAGE:-zenrl:latest}  # ZENRL_IMAGE: another tag or registry
  build:
    context: ..
    dockerfile: Dockerfile
  init: true  # signals reach zenrl, and a stop does not wait out the grace period
  restart: unless-stopped

# Every service but the router is a zenoh client of the router: clients never connect to each
# other, so actors scale without a mesh of links, and only the router needs a reachable port.
x-client-environment: &client-environment
  ZENRL_MODE: client
  ZENRL_CONNECT: tcp/router:7447
  ZENRL_LEASE_MS: "2000"
  # Containers do not share /dev/shm: zenoh's shared memory would fail between them.
  ZENRL_SHM: "false"
  ZENRL_ZENOH_CONFIG: /etc/zenrl/zenoh/client.json5

x-client-volume: &client-config
  ./zenoh/client.json5:/etc/zenrl/zenoh/client.json5:ro

# Healthy = this container holds an established TCP link to the router's port, i.e. its zenoh
# session is connected (`zenrl healthcheck client`, services/healthcheck.py: read from the
# container's own /proc/net/tcp{,6}). One command with no spaces in its arguments: podman's
# Docker API splits a healthcheck's arguments at spaces.
x-client-healthcheck: &client-healthcheck
  test: ["CMD", "zenrl", "healthcheck", "client"]
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 30s

x-after-router: &after-router
  router:
    condition: service_healthy

services:
  router:
    <<: *zenrl
    command: ["router"]
    environment:
      ZENRL_MODE: router
      ZENRL_LISTEN: tcp/0.0.0.0:7447
      ZENRL_LEASE_MS: "2000"
      ZENRL_SHM: "false"
      ZENRL_ZENOH_CONFIG: /etc/zenrl/zenoh/router.json5
      # With router-acl.json5 (an override file, docs/scale-out.md): one username per actor
      # machine, e.g. ZENRL_ACL_ACTOR_HOSTS=a1,a2. Empty: the shared `actor` username.
      ZENRL_ACL_ACTOR_HOSTS: ${ZENRL_ACL_ACTOR_HOSTS:-}
    volumes:
      - ./zenoh/router.json5:/etc/zenrl/zenoh/router.json5:ro
    ports:
      # Loopback only by default: an unauthenticated bus must not face the network. For actors on
      # other hosts set ZENRL_PUBLISH_ROUTER=0.0.0.0:7447, with auth or mTLS on (deploy/README.md).
      - "${ZENRL_PUBLISH_ROUTER:-127.0.0.1:7447}:7447"
    healthcheck:
      test: ["CMD", "zenrl", "healthcheck", "router"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  api:
    <<: *zenrl
    command: ["api"]
    environment:
      <<: *client-environment
      ZENRL_API_HOST: 0.0.0.0
      ZENRL_API_PORT: "8642"
      # For `docker compose exec api zenrl train ...`: talk to this API, not an embedded stack.
      ZENRL_API_URL: http://127.0.0.1:8642
      # Bearer token for every mutating call; compose refuses to start without it.
      ZENRL_API_TOKEN: ${ZENRL_API_TOKEN:?set ZENRL_API_TOKEN to a secret bearer token}
    volumes:
      - *client-config
      - zenrl-var:/app/var
    ports:
      # Loopback only by default; ZENRL_PUBLISH_API=0.0.0.0:8642 to serve the network.
      - "${ZENRL_PUBLISH_API:-127.0.0.1:8642}:8642"
    depends_on: *after-router
    healthcheck:
      test: ["CMD", "zenrl", "healthcheck", "api"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  learner:
    <<: *zenrl
    command: ["learner"]
    environment: *client-environment
    volumes:
      - *client-config
      - zenrl-var:/app/var  # checkpoints, beside the API's store
    depends_on: *after-router
    healthcheck: *client-healthcheck

  evaluator:
    <<: *zenrl
    command: ["evaluator"]
    environment: *client-environment
    volumes:
      - *client-config
      - zenrl-var:/app/var:ro  # so `checkpoint:/app/var/...` contenders of a final match resolve
    depends_on: *after-router
    healthcheck: *client-healthcheck

  # Scaled with `--scale sim_actor=N`: so no container_name and no host ports here.
  sim_actor:
    <<: *zenrl
    command: ["actor"]
    environment: *client-environment
    volumes:
      - *client-config
    depends_on: *after-router
    healthcheck: *client-healthcheck

volumes:
  zenrl-var:
