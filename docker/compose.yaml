# A zenohd router, two hotgpd daemons sharing the models between them, and two workers, all
# over TLS with user/password authentication and the router's access control. The Zenoh
# configs are the ones the network-namespace test uses (tests/test_netns_hosts.py), rendered
# by hotgp.deploy for these host names into docker/deploy/ (git-ignored: it holds the
# passwords and the CA):
#   make docker-deploy
#   docker compose -f docker/compose.yaml up --build
# Daemon a owns the models named a-*, daemon b those named b-* (--own). More workers: render
# more (make docker-deploy WORKERS="1 2 3") and add services like worker-1 with their own
# config file and model name.
name: hotgp

x-deploy-files: &deploy-files
  type: bind
  source: ./deploy
  target: /etc/hotgp
  read_only: true

x-hotgpd: &hotgpd
  build: { context: .., dockerfile: docker/Dockerfile.hotgpd }
  image: hotgpd:local
  depends_on:
    router: { condition: service_healthy }
  stop_signal: SIGTERM
  # hotgpd drains in-flight requests for up to 10 s after SIGTERM.
  stop_grace_period: 15s
  restart: unless-stopped

x-worker: &worker
  build: { context: .., dockerfile: docker/Dockerfile.worker }
  image: hotgp-worker:local
  depends_on:
    hotgpd-a: { condition: service_healthy }
    hotgpd-b: { condition: service_healthy }

services:
  router:
    build: { context: .., dockerfile: docker/Dockerfile.zenohd }
    image: hotgp-zenohd:1.10.2
    command: ["-c", "/etc/hotgp/router.json5"]
    volumes: [*deploy-files]
    ports: ["127.0.0.1:7447:7447"]
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/7447"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s
    restart: unless-stopped

  hotgpd-a:
    <<: *hotgpd
    command: ["--zenoh-config", "/etc/hotgp/hotgpd-a.json5", "--own", "hotgp/a-$$*", "--instance", "a"]
    volumes: [*deploy-files, "hotgpd-a-data:/data"]
    healthcheck:
      test: ["CMD", "hotgpd", "health", "--zenoh-config", "/etc/hotgp/monitor.json5", "--instance", "a", "--timeout", "5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  hotgpd-b:
    <<: *hotgpd
    command: ["--zenoh-config", "/etc/hotgp/hotgpd-b.json5", "--own", "hotgp/b-$$*", "--instance", "b"]
    volumes: [*deploy-files, "hotgpd-b-data:/data"]
    healthcheck:
      test: ["CMD", "hotgpd", "health", "--zenoh-config", "/etc/hotgp/monitor.json5", "--instance", "b", "--timeout", "5"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 60s

  worker-1:
    <<: *worker
    command:
      - train
      - --task=sparse-reacher
      - --method=hot-gp
      - --seed=0
      - --steps=5000
      - --model-name=a-worker1
      - --zenoh-config=/etc/hotgp/worker-1.json5
      - --run-dir=/runs/worker-1
      - --no-progress
    volumes: [*deploy-files, "runs:/runs"]

  worker-2:
    <<: *worker
    command:
      - train
      - --task=sparse-reacher
      - --method=hot-gp
      - --seed=1
      - --steps=5000
      - --model-name=b-worker2
      - --zenoh-config=/etc/hotgp/worker-2.json5
      - --run-dir=/runs/worker-2
      - --no-progress
    volumes: [*deploy-files, "runs:/runs"]

volumes:
  hotgpd-a-data:
  hotgpd-b-data:
  runs:
