# Prometheus configuration for deploy/docker-compose.yml.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - /etc/prometheus/alerts.yml

scrape_configs:
  - job_name: warden
    metrics_path: /metrics
    authorization:
      # A read-scoped token (the compose file's metrics-token service writes it).
      credentials_file: /warden-data/prometheus.token
    static_configs:
      - targets: ["warden:8080"]
