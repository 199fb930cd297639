# Warden with PostgreSQL, an OpenTelemetry Collector (Warden's spans over OTLP) feeding Tempo,
# Prometheus (scraping /metrics, evaluating prometheus/alerts.yml) and Grafana (the dashboard
# grafana/warden.json, Prometheus and Tempo provisioned). From the repository root:
#   docker compose -f deploy/docker-compose.yml up --build
# REST on :8080, gRPC on :50051, Prometheus on :9090, Grafana on :3000 (admin / admin).
# The admin token is printed in warden's log and kept in the warden-data volume (admin.token).
services:
  postgres:
    image: postgres:17.2-bookworm
    environment:
      POSTGRES_USER: warden
      POSTGRES_PASSWORD: warden
      POSTGRES_DB: warden
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U warden -d warden"]
      interval: 2s
      timeout: 3s
      retries: 30

  warden:
    build:
      context: ..
      dockerfile: Dockerfile
    image: warden:local
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      WARDEN__STORAGE__DATABASE_URL: postgres://warden:warden@postgres:5432/warden
      WARDEN__TELEMETRY__OTLP_ENDPOINT: http://otel-collector:4317
      WARDEN__TELEMETRY__OTLP_PROTOCOL: grpc
    ports:
      - "8080:8080"
      - "50051:50051"
    volumes:
      - warden-data:/data
    healthcheck:
      # The runtime image has no curl; the CLI asks the server itself.
      test: ["CMD", "warden", "job", "list", "--server", "http://127.0.0.1:8080"]
      interval: 5s
      timeout: 5s
      retries: 30

  # A read-scoped token for Prometheus, created once in the shared database and kept in the
  # data volume (the scrape reads it from there).
  metrics-token:
    image: warden:local
    depends_on:
      warden:
        condition: service_healthy
    environment:
      WARDEN__STORAGE__DATABASE_URL: postgres://warden:warden@postgres:5432/warden
    volumes:
      - warden-data:/data
    entrypoint: ["/bin/sh", "-c"]
    command: ["test -s /data/prometheus.token || warden token create --scope read --name prometheus > /data/prometheus.token"]
    restart: "no"

  otel-collector:
    image: otel/opentelemetry-collector-contrib:0.116.1
    command: ["--config=/etc/otelcol/collector.yaml"]
    depends_on:
      - tempo
    volumes:
      - ./otel/collector.yaml:/etc/otelcol/collector.yaml:ro

  tempo:
    image: grafana/tempo:2.6.1
    command: ["-config.file=/etc/tempo.yaml"]
    volumes:
      - ./tempo/tempo.yaml:/etc/tempo.yaml:ro
      - tempo-data:/var/tempo

  prometheus:
    image: prom/prometheus:v3.1.0
    depends_on:
      metrics-token:
        condition: service_completed_successfully
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=15d
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
      - warden-data:/warden-data:ro

  grafana:
    image: grafana/grafana:11.4.0
    depends_on:
      - prometheus
      - tempo
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: admin
    ports:
      - "3000:3000"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/warden.json:/var/lib/grafana/dashboards/warden.json:ro

volumes:
  pg-data:
  warden-data:
  tempo-data:
