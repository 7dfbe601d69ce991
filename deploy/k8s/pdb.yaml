# Voluntary disruptions (node drains) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: pose
  labels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
