# One zenohd router, one hotgpd, and a worker running a HOT-GP comparison through them.
#   docker compose -f docker/compose.yaml up --build
# More hotgpd instances can serve different models under different key prefixes
# (--key-prefix); more workers just point at the same router.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes: ["./zenoh/router.json5:/etc/zenoh/router.json5:ro"]
    ports: ["127.0.0.1:7447:7447"]
  hotgpd:
    build: { context: .., dockerfile: docker/Dockerfile.hotgpd }
    command: ["--zenoh-config", "/etc/zenoh/hotgpd.json5"]
    volumes:
      - "./zenoh/hotgpd.json5:/etc/zenoh/hotgpd.json5:ro"
      - hotgpd-data:/data
    depends_on: [router]
    stop_signal: SIGTERM
  worker:
    build: { context: .., dockerfile: docker/Dockerfile.worker }
    command:
      - compare
      - --task=sparse-reacher
      - --methods
      - hot-gp
      - sac
      - --seeds
      - "0"
      - "1"
      - --steps=5000
      - --zenoh-config=/etc/zenoh/worker.json5
      - --run-dir=/runs/compare
    volumes:
      - "./zenoh/worker.json5:/etc/zenoh/worker.json5:ro"
      - ../runs:/runs
    depends_on: [hotgpd]
volumes:
  hotgpd-data:
