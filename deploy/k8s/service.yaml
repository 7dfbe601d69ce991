# ClusterIP in front of the replicas: only ready pods (readinessProbe on /readyz) get traffic.
apiVersion: v1
kind: Service
metadata:
  name: pose
  labels: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: pose, app.kubernetes.io/component: service}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
