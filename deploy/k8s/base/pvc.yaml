---
# The model bundles (the folders `yolo3d export` writes: model.json and the ONNX graphs), one
# folder per bundle; the Deployment mounts it read-only at /models and serves
# YOLO3D_MODEL=/models/default. docs/deploy.md: how to put a bundle on it
# (../model-loader.yaml). A ConfigMap cannot hold it: its 1 MiB limit, and the graphs are binary.
#
# ReadWriteMany, because the pods of the HorizontalPodAutoscaler may run on several nodes at once
# (NFS, CephFS, EFS, Azure Files, Filestore...). On a one-node cluster (kind, minikube, k3s) whose
# storage offers only ReadWriteOnce, change the mode to that: pods on one node share such a volume.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: yolo3d-models
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: models
spec:
  accessModes:
    - ReadWriteMany
  resources:
    requests:
      # The shipped bundle is 2 MB; room for many.
      storage: 1Gi
