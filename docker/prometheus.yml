# Prometheus configuration of the compose deployment (docker-compose.yml mounts it at
# /etc/prometheus/prometheus.yml). Check with: promtool check config docker/prometheus.yml
global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 10s

# Relative to this file; `promtool check config` checks the rules too.
rule_files:
  - prometheus-rules.yml

scrape_configs:
  # Every replica of the pose service, GPU (`service`) or CPU (`service-cpu`). Docker's DNS
  # answers a compose service name with one A record per running container, so
  # `docker compose up --scale service=3` gives three targets; the name of the variant that is
  # not running does not resolve and gives none.
  - job_name: pose-service
    metrics_path: /metrics
    dns_sd_configs:
      - names: [service, service-cpu]
        type: A
        port: 8000
        refresh_interval: 15s
    relabel_configs:
      # Which compose service (variant) a target belongs to.
      - source_labels: [__meta_dns_name]
        target_label: service

  # The `pose` replicas of the `scale` profile (`docker compose --profile scale up --scale pose=3`):
  # one target per replica, found the same way. Their `job` label is set to pose-service so that
  # the dashboard and the alert rules cover them unchanged; `service` tells them apart.
  - job_name: pose-replicas
    metrics_path: /metrics
    dns_sd_configs:
      - names: [pose]
        type: A
        port: 8000
        refresh_interval: 15s
    relabel_configs:
      - source_labels: [__meta_dns_name]
        target_label: service
      - target_label: job
        replacement: pose-service

  - job_name: prometheus
    static_configs:
      - targets: [localhost:9090]
