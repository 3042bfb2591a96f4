# Example only: create the real secret out of band, e.g.
#   kubectl create secret generic sa6d --from-literal=api-key="$(openssl rand -hex 32)"
apiVersion: v1
kind: Secret
metadata:
  name: sa6d
type: Opaque
stringData:
  api-key: change-me
