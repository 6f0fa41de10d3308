# The whole system on one machine: fp-serve, sim workers driving it, Prometheus, Grafana.
#
#   FP_MODELS_DIR=$PWD/runs FP_CKPT=door-open.pt docker compose -f deploy/compose.yaml up --build
#
# Grafana: http://localhost:3000 (dashboard "FlowPolicy serving"), Prometheus: http://localhost:9090.
# More load: `--scale sim_worker=8`. Settings (environment or an .env file next to this file):
#   FP_MODELS_DIR  folder holding checkpoints, mounted read-only at /models (default ../runs)
#   FP_CKPT        checkpoint file in it to serve (default door-open.pt); its stem is the model name
#   FP_TASK        Metaworld task the sim workers run (default door-open); must match the checkpoint
#   SIM_WORKERS    sim_worker replicas (default 2); SIM_EPISODES episodes per run (default 20)
#   FP_IMAGE       image tag (default flowpolicy-serving:cpu)
name: flowpolicy

x-image: &image
  image: ${FP_IMAGE:-flowpolicy-serving:cpu}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    target: cpu

services:
  fp-serve:
    <<: *image
    # Entry point (image): fp-serve --host 0.0.0.0 --port 50051 --metrics-port 9090
    # Also serves zenoh on 7447 (workers: `--server zenoh/tcp/fp-serve:7447` to use it).
    command: ["--ckpt", "/models/${FP_CKPT:-door-open.pt}", "--grace", "10", "--zenoh-listen", "tcp/0.0.0.0:7447"]
    volumes:
      - ${FP_MODELS_DIR:-../runs}:/models:ro
    ports:
      - "50051:50051"
      - "7447:7447"
    # --grace 10 for in-flight requests, plus margin before Docker sends SIGKILL.
    stop_grace_period: 15s
    # The image's HEALTHCHECK probes grpc.health.v1; workers start once it reports SERVING.
    restart: unless-stopped

  sim_worker:
    <<: *image
    entrypoint: ["sim_worker"]
    command:
      - --task
      - ${FP_TASK:-door-open}
      - --server
      - fp-serve:50051
      - --episodes
      - "${SIM_EPISODES:-20}"
    depends_on:
      fp-serve:
        condition: service_healthy
    deploy:
      replicas: ${SIM_WORKERS:-2}
    # The image's health check probes a gRPC server; a worker is a client and has none.
    healthcheck:
      disable: true
    # Workers run their episodes, print a summary and exit; restarting keeps load on the dashboards.
    restart: unless-stopped
    init: true

  prometheus:
    image: prom/prometheus:v2.53.3
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
      - --web.enable-lifecycle
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules:/etc/prometheus/rules:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.4.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/flowpolicy/flowpolicy-serving.json
    volumes:
      - ./grafana/provisioning/datasources:/etc/grafana/provisioning/datasources:ro
      - ./grafana/provisioning/dashboards:/etc/grafana/provisioning/dashboards:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards/flowpolicy:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
