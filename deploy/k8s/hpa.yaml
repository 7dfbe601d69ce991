# Scale on the requests each replica is answering (pose_inflight_requests, a gauge every replica
# exports). The metric reaches the HPA through the custom metrics API, e.g. prometheus-adapter with
# the rule in docs/deploy.md. Target: 2 in flight per replica (one GPU serves about 2 at once
# without queueing beyond max_batch).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pose
  labels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: pose}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric: {name: pose_inflight_requests}
        target: {type: AverageValue, averageValue: "2"}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies: [{type: Pods, value: 2, periodSeconds: 60}]
    scaleDown:
      # A new replica costs a model load and warm-up: shrink slowly.
      stabilizationWindowSeconds: 300
      policies: [{type: Pods, value: 1, periodSeconds: 120}]
