# The file store: one replica per data volume, objects live on the pod's persistent volume.
# The alternative to the replicated set of kustomization.yaml (PostgreSQL); apply one, not both:
#   kubectl apply -f deploy/k8s/service.yaml -f deploy/k8s/statefulset.yaml
# (create the secret first, see ../secret.example.yaml)
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: sa6d
  labels: {app: sa6d}
spec:
  serviceName: sa6d
  replicas: 1
  selector:
    matchLabels: {app: sa6d}
  template:
    metadata:
      labels: {app: sa6d}
    spec:
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: sa6d-server
          image: sa6d-server:latest
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
          env:
            - name: SA6D_API_KEY
              valueFrom:
                secretKeyRef: {name: sa6d, key: api-key}
            - {name: SA6D_DATA_DIR, value: /var/lib/sa6d}
            - {name: SA6D_MAX_CONCURRENT_ESTIMATES, value: "2"}
            - {name: SA6D_DRAIN_TIMEOUT_S, value: "30"}
          readinessProbe:
            httpGet: {path: /ready, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /health, port: http}
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:
            httpGet: {path: /health, port: http}
            periodSeconds: 2
            failureThreshold: 60
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {cpu: "2", memory: 8Gi}
          volumeMounts:
            - {name: data, mountPath: /var/lib/sa6d}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
