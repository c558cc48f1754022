---
# `kubectl apply -k deploy/k8s/gpu`: the same service on the GPU image (Dockerfile target `gpu`,
# onnxruntime-gpu, CUDA 13) on nodes with an NVIDIA GPU, one GPU per pod. It replaces the CPU
# deployment of the namespace (the same names): one or the other. docs/deploy.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
# Your registry's copy of `docker build --target gpu -t yolo3d:gpu .`
images:
  - name: yolo3d
    newName: yolo3d
    newTag: gpu
patches:
  - path: deployment-gpu.yaml
