# Headless: DNS returns one A record per ready pod, and gRPC clients with the round_robin policy
# (`dns:///fp-serve.<namespace>.svc.cluster.local:50051`) open a connection to each and spread streams
# over them. A ClusterIP (L4) Service would balance TCP connections, and a gRPC channel is one
# long-lived HTTP/2 connection: every stream of a client would stay pinned to one pod. fp-serve's
# --max-connection-age-s (default 300) makes clients re-resolve, so they also find pods added later.
# zenoh: a robot connects to `tcp/fp-serve.<namespace>.svc.cluster.local:7447` (one pod per resolved
# name), or every pod connects (--zenoh-connect) to a zenoh router that the robots share.
apiVersion: v1
kind: Service
metadata:
  name: fp-serve
  labels:
    app.kubernetes.io/name: fp-serve
    app.kubernetes.io/component: policy-server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: fp-serve
  ports:
    - name: grpc
      port: 50051
      targetPort: 50051
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: 9090
      protocol: TCP
      appProtocol: http
    - name: zenoh
      port: 7447
      targetPort: 7447
      protocol: TCP
