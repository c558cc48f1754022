---
# A node drain or upgrade takes the pods down one at a time, never the last one.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: yolo3d
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: yolo3d
      app.kubernetes.io/component: server
  # A pod that is not ready (a crash loop, a bad bundle) never blocks a drain.
  unhealthyPodEvictionPolicy: AlwaysAllow
