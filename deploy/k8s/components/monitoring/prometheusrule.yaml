# Generated from deploy/prometheus/rules/flowpolicy.rules.yml by
# `python deploy/prometheus/sync_prometheusrule.py`: edit the rules file, not this one.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: fp-serve
  labels:
    app.kubernetes.io/name: fp-serve
spec:
  groups:
  - name: flowpolicy.recording
    rules:
    - record: model_transport:flowpolicy_request_duration_seconds_bucket:rate5m
      expr: sum by (model, transport, le) (rate(flowpolicy_request_duration_seconds_bucket[5m]))
    - record: model_transport:flowpolicy_request_duration_seconds:p50_5m
      expr: histogram_quantile(0.50, model_transport:flowpolicy_request_duration_seconds_bucket:rate5m)
    - record: model_transport:flowpolicy_request_duration_seconds:p90_5m
      expr: histogram_quantile(0.90, model_transport:flowpolicy_request_duration_seconds_bucket:rate5m)
    - record: model_transport:flowpolicy_request_duration_seconds:p99_5m
      expr: histogram_quantile(0.99, model_transport:flowpolicy_request_duration_seconds_bucket:rate5m)
    - record: model:flowpolicy_requests:rate5m
      expr: sum by (model) (rate(flowpolicy_requests_total[5m]))
    - record: model:flowpolicy_request_errors:rate5m
      expr: sum by (model) (rate(flowpolicy_requests_total{code!="OK"}[5m]))
    - record: model:flowpolicy_request_errors:ratio_rate5m
      expr: model:flowpolicy_request_errors:rate5m / model:flowpolicy_requests:rate5m
    - record: model_instance:flowpolicy_queue_utilization:ratio
      expr: max by (model, instance) (flowpolicy_queue_depth / flowpolicy_queue_capacity)
    - record: model:flowpolicy_batch_size:mean_rate5m
      expr: sum by (model) (rate(flowpolicy_batch_size_sum[5m])) / sum by (model) (rate(flowpolicy_batch_size_count[5m]))
  - name: flowpolicy.alerts
    rules:
    - alert: FlowPolicyActLatencyAboveControlPeriod
      expr: model_transport:flowpolicy_request_duration_seconds:p99_5m > 0.033
      for: 5m
      labels:
        severity: critical
      annotations:
        summary: p99 Act latency of {{ $labels.model }} ({{ $labels.transport }}) is {{ $value | humanizeDuration
          }}
        description: 'The server-side p99 Act latency of model {{ $labels.model }} over {{ $labels.transport
          }} has been above the 33 ms control period (30 Hz) for 5 minutes. Check the queue-wait and inference
          panels: queue wait means too few replicas, inference time a slow device.'
    - alert: FlowPolicyErrorRatioHigh
      expr: model:flowpolicy_request_errors:ratio_rate5m > 0.01
      for: 5m
      labels:
        severity: warning
      annotations:
        summary: '{{ $value | humanizePercentage }} of Act requests to {{ $labels.model }} fail'
        description: More than 1% of the requests to model {{ $labels.model }} answered with a code other
          than OK for 5 minutes. The "errors by code" panel shows which codes.
    - alert: FlowPolicyQueueSaturated
      expr: model_instance:flowpolicy_queue_utilization:ratio > 0.8
      for: 2m
      labels:
        severity: warning
      annotations:
        summary: Request queue of {{ $labels.model }} on {{ $labels.instance }} is {{ $value | humanizePercentage
          }} full
        description: The bounded request queue of model {{ $labels.model }} has been over 80% full for
          2 minutes; when full, requests are refused with RESOURCE_EXHAUSTED. Add replicas or GPUs.
    - alert: FlowPolicyRequestsShed
      expr: sum by (model) (rate(flowpolicy_requests_total{code="RESOURCE_EXHAUSTED"}[5m])) > 0
      for: 1m
      labels:
        severity: warning
      annotations:
        summary: '{{ $labels.model }} refuses requests: queue full'
        description: Model {{ $labels.model }} answered RESOURCE_EXHAUSTED (queue full) for the last minute.
    - alert: FlowPolicyCheckpointRefused
      expr: sum by (model, instance) (increase(flowpolicy_model_loads_total{result="refused"}[10m])) >
        0
      labels:
        severity: warning
      annotations:
        summary: A new checkpoint of {{ $labels.model }} was refused on {{ $labels.instance }}
        description: A checkpoint of model {{ $labels.model }} failed the load checks in the last 10 minutes
          (corrupt, lying header, or other shapes); the previous version is still serving. The server's
          log line "refused" says why.
    - alert: FlowPolicyNoTargetsUp
      expr: absent(up{job="fp-serve"} == 1)
      for: 1m
      labels:
        severity: critical
      annotations:
        summary: No fp-serve target is up
        description: 'Prometheus has scraped no healthy fp-serve target for a minute: the servers are
          down, or service discovery finds none.'
