# The pose service on Kubernetes: one GPU per replica, models from an S3 bucket (docs/deploy.md).
#   kubectl create secret generic pose-models-s3 \
#       --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=...
#   kubectl apply -f deploy/k8s/
# Every replica follows POSE_MODEL in the bucket and hot-reloads when the alias moves; a replica
# is in the Service's endpoints only while GET /readyz answers 200 (model loaded and warmed up).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pose
  labels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
spec:
  replicas: 3
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
      annotations:
        # For a Prometheus that discovers pods by annotation (the Prometheus Operator: a PodMonitor
        # on these labels, port http).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # More than POSE_SHUTDOWN_GRACE_S (15 s): in-flight requests finish before SIGKILL.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: pose
          image: fcgf6d/pose-service:gpu
          imagePullPolicy: IfNotPresent
          args: [python, -m, service, --host, 0.0.0.0, --port, "8000"]
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: POSE_MODEL_STORE, value: "s3://models/store"}
            - {name: POSE_MODEL, value: "lmo@production"}
            - {name: POSE_DEVICE, value: cuda}
            - {name: POSE_LOG_FORMAT, value: json}
            - {name: POSE_RELOAD_POLL_S, value: "5"}
            - {name: POSE_MODEL_CACHE, value: /cache}
            # MinIO / Ceph RGW in the cluster; drop it for AWS S3 (then set AWS_REGION).
            - {name: AWS_ENDPOINT_URL, value: "http://minio.models.svc:9000"}
            - {name: AWS_REGION, value: us-east-1}
          envFrom:
            - secretRef: {name: pose-models-s3}
          resources:
            requests: {cpu: "2", memory: 6Gi, nvidia.com/gpu: 1}
            limits: {memory: 12Gi, nvidia.com/gpu: 1}
          # Loading, verifying and warming up a version takes up to a minute or two on a cold cache:
          # the startup probe holds the liveness probe off until /healthz answers.
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            failureThreshold: 60
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
            successThreshold: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: cache, mountPath: /cache}
            - {name: tmp, mountPath: /tmp}
      volumes:
        # The verified local copy of the served version (about 35 MB each; two kept).
        - name: cache
          emptyDir: {sizeLimit: 1Gi}
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
