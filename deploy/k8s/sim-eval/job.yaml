# completions x EPISODES_PER_INDEX episodes in all (10 x 20 = 200). Index k evaluates environment
# seed SEED_BASE + k, episodes 0 .. EPISODES_PER_INDEX-1; sim_worker gives episode i under seed s the
# layout of (s, i) alone, so indices never share a layout and a retried index replays its own.
apiVersion: batch/v1
kind: Job
metadata:
  name: sim-eval
  labels:
    app.kubernetes.io/name: sim-worker
    app.kubernetes.io/component: evaluation
spec:
  completionMode: Indexed
  completions: 10
  parallelism: 5
  # A failing index is retried on its own (up to 2 times) without failing the others.
  backoffLimitPerIndex: 2
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sim-worker
        app.kubernetes.io/component: evaluation
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sim-worker
          image: flowpolicy-serving:cpu
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          # JOB_COMPLETION_INDEX is set by the Job controller for Indexed Jobs.
          args:
            - >-
              exec sim_worker
              --task "$FP_TASK"
              --server "$FP_SERVER"
              --episodes "$EPISODES_PER_INDEX"
              --seed "$((SEED_BASE + JOB_COMPLETION_INDEX))"
          env:
            - name: FP_TASK
              value: door-open
            - name: EPISODES_PER_INDEX
              value: "20"
            # Clear of the seeds demos are usually collected with (fp-collect --seed 0 ...).
            - name: SEED_BASE
              value: "1000"
            - name: POD_NAMESPACE
              valueFrom:
                fieldRef:
                  fieldPath: metadata.namespace
            # The headless Service: one address per fp-serve pod (see ../service.yaml).
            - name: FP_SERVER
              value: dns:///fp-serve.$(POD_NAMESPACE).svc.cluster.local:50051
            - name: MUJOCO_GL
              value: egl
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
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
