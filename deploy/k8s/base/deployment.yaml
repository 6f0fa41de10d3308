# fp-serve pods. The container ports, probe ports and --port/--metrics-port/--zenoh-listen must agree, and
# terminationGracePeriodSeconds must cover the preStop pause plus --grace (tests/deploy checks both).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fp-serve
  labels:
    app.kubernetes.io/name: fp-serve
    app.kubernetes.io/component: policy-server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: fp-serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never below the current capacity during a rollout: a new pod is SERVING before an old one goes.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fp-serve
        app.kubernetes.io/component: policy-server
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # 5 s preStop pause + 10 s --grace for in-flight requests + 5 s margin before SIGKILL.
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: fp-serve
      containers:
        - name: fp-serve
          image: flowpolicy-serving:cpu
          imagePullPolicy: IfNotPresent
          command: ["fp-serve"]
          args:
            - --ckpt
            - /models/door-open.pt
            - --host
            - 0.0.0.0
            - --port
            - "50051"
            - --metrics-port
            - "9090"
            - --device
            - $(FP_DEVICE)
            - --max-batch-size
            - "32"
            - --max-delay-ms
            - "2"
            - --max-queue
            - "256"
            - --grace
            - "10"
            # The robot data plane: each model also as the zenoh queryable flowpolicy/<model>/act.
            - --zenoh-listen
            - tcp/0.0.0.0:7447
          env:
            - name: FP_DEVICE
              value: cpu
            # torch sizes its thread pool from the node's cores, not the pod's limit: oversubscribed
            # threads are throttled by the CFS quota and show up as p99 latency.
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: fp-serve
                  resource: limits.cpu
                  divisor: "1"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          # Native gRPC probes on grpc.health.v1: SERVING only after every checkpoint is loaded and
          # warmed up, NOT_SERVING as soon as SIGTERM starts the drain.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Let the endpoint removal reach DNS and clients before the server stops taking streams.
            preStop:
              exec:
                command: ["sleep", "5"]
          # requests == limits: Guaranteed QoS, so the kubelet's static CPU manager (where enabled)
          # pins whole cores and latency does not depend on the neighbours.
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "2"
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
