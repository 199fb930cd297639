# Prometheus alerting rules for Warden (rule_files: [alerts.yml]). Metrics: docs/operations.md#metrics.
# Thresholds are starting points; the act latency one follows the serving target of about a
# millisecond per action, with room for queueing.
groups:
  - name: warden
    rules:
      - alert: WardenJobsFailing
        expr: sum by (algorithm) (increase(warden_job_attempts_total{state="failed"}[30m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.algorithm }} job attempts are failing"
          description: "{{ $value | humanize }} {{ $labels.algorithm }} attempts failed in the last 30 minutes; the jobs' `error` fields say why (GET /v1/jobs?state=failed)."

      - alert: WardenQueueNotDraining
        expr: min_over_time(warden_queue_depth[30m]) > 0 and on() sum(increase(warden_job_attempts_total[30m])) == 0
        for: 10m
        labels:
          severity: critical
        annotations:
          summary: "Jobs are queued but no attempt has ended for 30 minutes"
          description: "{{ $value }} jobs queued. Are workers running (warden_worker_busy, `jobs.workers`) and renewing leases (warden_worker_heartbeats_total)?"

      - alert: WardenLeasesLost
        expr: sum(increase(warden_leases_lost_total[15m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "Workers lost job leases"
          description: "{{ $value | humanize }} attempts found another worker owning their job in 15 minutes: heartbeats are late (overloaded host, database latency) or `jobs.lease_secs` is too short."

      - alert: WardenActLatencyHigh
        expr: |
          histogram_quantile(0.99, sum by (le, policy) (rate(warden_act_compute_seconds_bucket[5m]))) > 0.005
          or
          histogram_quantile(0.99, sum by (le, policy) (rate(warden_act_queue_seconds_bucket[5m]))) > 0.005
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Act compute or queue p99 above 5 ms for {{ $labels.policy }}"
          description: "p99 {{ $value | humanizeDuration }} (compute per action, or the wait before it); see warden_act_rejected_total and the serving limits in docs/operations.md."

      - alert: WardenActRejecting
        expr: sum by (policy) (rate(warden_act_rejected_total[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Act calls to {{ $labels.policy }} are refused for overload"
          description: "{{ $value | humanize }} refusals per second over 5 minutes."

      - alert: WardenCostBranchShareJump
        expr: |
          (
            sum by (policy) (rate(warden_act_branch_total{branch="COST"}[10m]))
              / sum by (policy) (rate(warden_act_branch_total[10m]))
          ) > 0.2
          and
          (
            sum by (policy) (rate(warden_act_branch_total{branch="COST"}[10m]))
              / sum by (policy) (rate(warden_act_branch_total[10m]))
          ) > 2 * (
            sum by (policy) (rate(warden_act_branch_total{branch="COST"}[6h] offset 10m))
              / sum by (policy) (rate(warden_act_branch_total[6h] offset 10m))
          )
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.policy }} sends more than twice its usual share of states to the COST branch"
          description: "COST share {{ $value | humanizePercentage }} over 10 minutes: the served states are closer to the safety boundary than in the last 6 hours (warden_act_v_h_low)."

      - alert: WardenServerErrors
        expr: |
          (
            sum by (protocol, route) (rate(warden_requests_total{protocol="http", status=~"5.."}[5m]))
            or
            sum by (protocol, route) (rate(warden_requests_total{protocol="grpc", status=~"Internal|Unknown|DataLoss"}[5m]))
          ) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.protocol }} {{ $labels.route }} answers with server errors"
          description: "{{ $value | humanize }} per second over 5 minutes; the server's logs carry the request ids."

      - alert: WardenOtlpSpansDropped
        expr: sum by (reason) (increase(warden_otlp_spans_dropped_total[15m])) > 0
        for: 15m
        labels:
          severity: info
        annotations:
          summary: "Spans are dropped before reaching the OpenTelemetry collector ({{ $labels.reason }})"
          description: "{{ $value | humanize }} spans in 15 minutes: `export_failed` — the collector at telemetry.otlp_endpoint is unreachable or refusing; `queue_full` — more spans than telemetry.max_queued_spans wait for export."
