# Optional: the catalogue database inside the cluster, run by the CloudNativePG operator (install
# the operator first), as the alternative to a managed PostgreSQL. Not part of kustomization.yaml.
#   kubectl apply -f deploy/k8s/postgres-cnpg.yaml
# The operator writes the application credentials to the secret sa6d-pg-app; its `uri` is the
# URL for the sa6d secret's store-url (see ../secret.example.yaml). Point the replicas at the
# primary (the sa6d-pg-rw service, which that uri names): LISTEN/NOTIFY and writes need it, and a
# transaction-pooling proxy in between would drop the LISTEN.
apiVersion: postgresql.cnpg.io/v1
kind: Cluster
metadata:
  name: sa6d-pg
  labels: {app: sa6d}
spec:
  # One primary and two standbys; the operator fails over and keeps its own disruption budget.
  # The operator's default PostgreSQL image is used; set imageName to pin a major version (15+).
  instances: 3
  bootstrap:
    initdb:
      database: sa6d
      owner: sa6d
  postgresql:
    parameters:
      # Each replica holds a connection pool and one listening connection; 10 replicas fit.
      max_connections: "200"
      shared_buffers: 256MB
  storage:
    size: 20Gi
  resources:
    requests: {cpu: 500m, memory: 1Gi}
    limits: {memory: 2Gi}
