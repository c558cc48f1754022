---
# An example of the API key Secret the Deployment reads (YOLO3D_API_KEY from key `api-key`).
# Not part of the kustomization, so `kubectl apply -k` never installs this placeholder; make the
# real one with a random key instead (docs/deploy.md):
#   kubectl create secret generic yolo3d-api-key --from-literal=api-key="$(openssl rand -hex 32)"
apiVersion: v1
kind: Secret
metadata:
  name: yolo3d-api-key
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: server
type: Opaque
stringData:
  api-key: replace-me-with-a-random-key
