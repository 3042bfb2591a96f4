# The replicated deployment: kubectl apply -k deploy/k8s/
# Not listed: statefulset.yaml (the single-replica file store, the alternative to this set) and
# postgres-cnpg.yaml (optional: the database in the cluster, needs the CloudNativePG operator).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - service.yaml
  - deployment.yaml
  - hpa.yaml
  - pdb.yaml
