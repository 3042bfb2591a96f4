# Stateless replicas over one PostgreSQL catalogue (the database URL comes from the secret, see
# ../secret.example.yaml; postgres-cnpg.yaml is one way to run the database in the cluster).
# Apply: kubectl apply -k deploy/k8s/   (service, this deployment, its autoscaler and budget)
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sa6d
  labels: {app: sa6d}
spec:
  replicas: 3
  selector:
    matchLabels: {app: sa6d}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app: sa6d}
    spec:
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      # Spread the replicas so that losing one node keeps the others serving.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app: sa6d}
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
            - name: SA6D_STORE
              valueFrom:
                secretKeyRef: {name: sa6d, key: store-url}
            - {name: SA6D_MODEL_CACHE_MB, value: "2048"}
            - {name: SA6D_MAX_CONCURRENT_ESTIMATES, value: "2"}
            - {name: SA6D_DRAIN_TIMEOUT_S, value: "30"}
          # /ready includes the database: a replica that cannot reach it leaves the Service.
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
          # Limit: the model cache (2 GiB) plus the inference working set, with headroom.
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {cpu: "2", memory: 6Gi}
          volumeMounts:
            - {name: scratch, mountPath: /var/lib/sa6d}
      volumes:
        # The image declares its data directory a volume; with the catalogue in PostgreSQL it
        # holds nothing that must outlive the pod.
        - name: scratch
          emptyDir: {sizeLimit: 1Gi}
