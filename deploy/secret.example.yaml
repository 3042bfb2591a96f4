# Example only: create the real secret out of band, e.g.
#   kubectl create secret generic sa6d --from-literal=api-key="$(openssl rand -hex 32)" \
#     --from-literal=store-url='postgres://sa6d:PASSWORD@HOST:5432/sa6d'
# api-key: both manifests. store-url: the replicated Deployment (deployment.yaml) only, the
# catalogue database; with k8s/postgres-cnpg.yaml take the operator's URL:
#     --from-literal=store-url="$(kubectl get secret sa6d-pg-app -o jsonpath='{.data.uri}' | base64 -d)"
# Characters such as @ : / in the password must be percent-encoded in the URL.
apiVersion: v1
kind: Secret
metadata:
  name: sa6d
type: Opaque
stringData:
  api-key: change-me
  store-url: postgres://sa6d:change-me@sa6d-pg-rw:5432/sa6d
