# Scales the replicas on CPU: estimates are CPU-bound, and every replica serves every object.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sa6d
  labels: {app: sa6d}
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: sa6d
  minReplicas: 3
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    # A new replica loads its models from the database on demand: scale down slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 60}
