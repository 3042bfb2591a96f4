# Keeps all but one replica serving through node drains and cluster upgrades.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sa6d
  labels: {app: sa6d}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app: sa6d}
