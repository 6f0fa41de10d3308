# promtool test rules deploy/prometheus/tests/flowpolicy.rules.test.yml
# Series notation: 'a+bxn' = a, a+b, ... (n+1 samples, one per interval).
rule_files:
  - ../rules/flowpolicy.rules.yml

evaluation_interval: 1m

tests:
  # Slow model: every request in the (50 ms, 100 ms] bucket, p99 = 99.5 ms > 33 ms. Fast model: all
  # in (1 ms, 2.5 ms], no alert. The alert is pending first, firing after 5 minutes above.
  - interval: 1m
    input_series:
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="slow",transport="grpc",le="0.001"}'
        values: '0x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="slow",transport="grpc",le="0.0025"}'
        values: '0x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="slow",transport="grpc",le="0.05"}'
        values: '0x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="slow",transport="grpc",le="0.1"}'
        values: '0+600x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="slow",transport="grpc",le="+Inf"}'
        values: '0+600x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="fast",transport="grpc",le="0.001"}'
        values: '0x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="fast",transport="grpc",le="0.0025"}'
        values: '0+600x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="fast",transport="grpc",le="0.05"}'
        values: '0+600x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="fast",transport="grpc",le="0.1"}'
        values: '0+600x20'
      - series: 'flowpolicy_request_duration_seconds_bucket{job="fp-serve",instance="a",model="fast",transport="grpc",le="+Inf"}'
        values: '0+600x20'
    promql_expr_test:
      # In microseconds, rounded: bucket interpolation is not exact in binary floating point.
      - expr: round(1e6 * model_transport:flowpolicy_request_duration_seconds:p99_5m)
        eval_time: 10m
        exp_samples:
          - labels: '{model="slow",transport="grpc"}'
            value: 99500
          - labels: '{model="fast",transport="grpc"}'
            value: 2485
      - expr: round(1e6 * model_transport:flowpolicy_request_duration_seconds:p50_5m{model="slow"})
        eval_time: 10m
        exp_samples:
          - labels: '{model="slow",transport="grpc"}'
            value: 75000
    alert_rule_test:
      - alertname: FlowPolicyActLatencyAboveControlPeriod
        eval_time: 4m
        exp_alerts: []
      - alertname: FlowPolicyActLatencyAboveControlPeriod
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: critical
              model: slow
              transport: grpc
            exp_annotations:
              summary: "p99 Act latency of slow (grpc) is 99.5ms"
              description: "The server-side p99 Act latency of model slow over grpc has been above the 33 ms control period (30 Hz) for 5 minutes. Check the queue-wait and inference panels: queue wait means too few replicas, inference time a slow device."

  # Errors: "bad" answers 2% non-OK (alert), "good" 0.5% (no alert); queue full -> shed alert.
  - interval: 1m
    input_series:
      - series: 'flowpolicy_requests_total{job="fp-serve",instance="a",model="bad",code="OK",transport="grpc"}'
        values: '0+5880x20'
      - series: 'flowpolicy_requests_total{job="fp-serve",instance="a",model="bad",code="INVALID_ARGUMENT",transport="grpc"}'
        values: '0+60x20'
      - series: 'flowpolicy_requests_total{job="fp-serve",instance="a",model="bad",code="RESOURCE_EXHAUSTED",transport="grpc"}'
        values: '0+60x20'
      - series: 'flowpolicy_requests_total{job="fp-serve",instance="a",model="good",code="OK",transport="grpc"}'
        values: '0+5970x20'
      - series: 'flowpolicy_requests_total{job="fp-serve",instance="a",model="good",code="INVALID_ARGUMENT",transport="zenoh"}'
        values: '0+30x20'
    promql_expr_test:
      - expr: model:flowpolicy_request_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'model:flowpolicy_request_errors:ratio_rate5m{model="bad"}'
            value: 0.02
          - labels: 'model:flowpolicy_request_errors:ratio_rate5m{model="good"}'
            value: 0.005
      - expr: model:flowpolicy_requests:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'model:flowpolicy_requests:rate5m{model="bad"}'
            value: 100
          - labels: 'model:flowpolicy_requests:rate5m{model="good"}'
            value: 100
    alert_rule_test:
      - alertname: FlowPolicyErrorRatioHigh
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: warning
              model: bad
            exp_annotations:
              summary: "2% of Act requests to bad fail"
              description: "More than 1% of the requests to model bad answered with a code other than OK for 5 minutes. The \"errors by code\" panel shows which codes."
      - alertname: FlowPolicyRequestsShed
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              severity: warning
              model: bad
            exp_annotations:
              summary: "bad refuses requests: queue full"
              description: "Model bad answered RESOURCE_EXHAUSTED (queue full) for the last minute."

  # A refused checkpoint fires at once; loaded ones never do.
  - interval: 1m
    input_series:
      - series: 'flowpolicy_model_loads_total{job="fp-serve",instance="a",model="door-open",result="refused"}'
        values: '0 0 1 1 1'
      - series: 'flowpolicy_model_loads_total{job="fp-serve",instance="a",model="door-open",result="loaded"}'
        values: '0 1 2 3 4'
    alert_rule_test:
      - alertname: FlowPolicyCheckpointRefused
        eval_time: 1m
        exp_alerts: []
      - alertname: FlowPolicyCheckpointRefused
        eval_time: 3m
        exp_alerts:
          - exp_labels:
              severity: warning
              model: door-open
              instance: a
            exp_annotations:
              summary: "A new checkpoint of door-open was refused on a"
              description: "A checkpoint of model door-open failed the load checks in the last 10 minutes (corrupt, lying header, or other shapes); the previous version is still serving. The server's log line \"refused\" says why."

  # Queue at 90% for long enough fires; 40% never does; 90% for only one minute is still pending.
  - interval: 1m
    input_series:
      - series: 'flowpolicy_queue_depth{job="fp-serve",instance="a",model="busy"}'
        values: '230x10'
      - series: 'flowpolicy_queue_capacity{job="fp-serve",instance="a",model="busy"}'
        values: '256x10'
      - series: 'flowpolicy_queue_depth{job="fp-serve",instance="a",model="calm"}'
        values: '100x10'
      - series: 'flowpolicy_queue_capacity{job="fp-serve",instance="a",model="calm"}'
        values: '256x10'
      - series: 'flowpolicy_batch_size_sum{job="fp-serve",instance="a",model="busy"}'
        values: '0+4800x10'
      - series: 'flowpolicy_batch_size_count{job="fp-serve",instance="a",model="busy"}'
        values: '0+600x10'
    promql_expr_test:
      - expr: model:flowpolicy_batch_size:mean_rate5m
        eval_time: 6m
        exp_samples:
          - labels: 'model:flowpolicy_batch_size:mean_rate5m{model="busy"}'
            value: 8
    alert_rule_test:
      - alertname: FlowPolicyQueueSaturated
        eval_time: 1m
        exp_alerts: []
      - alertname: FlowPolicyQueueSaturated
        eval_time: 5m
        exp_alerts:
          - exp_labels:
              severity: warning
              model: busy
              instance: a
            exp_annotations:
              summary: "Request queue of busy on a is 89.84% full"
              description: "The bounded request queue of model busy has been over 80% full for 2 minutes; when full, requests are refused with RESOURCE_EXHAUSTED. Add replicas or GPUs."

  # No target up: one target down fires; the other target up keeps it quiet.
  - interval: 1m
    input_series:
      - series: 'up{job="fp-serve",instance="a"}'
        values: '1 1 0 0 0 0 0'
      - series: 'up{job="fp-serve",instance="b"}'
        values: '0 0 0 0 0 0 0'
    alert_rule_test:
      - alertname: FlowPolicyNoTargetsUp
        eval_time: 1m
        exp_alerts: []
      - alertname: FlowPolicyNoTargetsUp
        eval_time: 5m
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: No fp-serve target is up
              description: "Prometheus has scraped no healthy fp-serve target for a minute: the servers are down, or service discovery finds none."

  # Nothing discovered at all (no `up` series) fires too; another job's target does not count.
  - interval: 1m
    input_series:
      - series: 'up{job="prometheus",instance="localhost:9090"}'
        values: '1x5'
    alert_rule_test:
      - alertname: FlowPolicyNoTargetsUp
        eval_time: 3m
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: No fp-serve target is up
              description: "Prometheus has scraped no healthy fp-serve target for a minute: the servers are down, or service discovery finds none."
