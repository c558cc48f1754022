---
# The CPU deployment of the yolo3d service. Built by ../kustomization.yaml (the CPU image) and
# ../gpu/kustomization.yaml (the GPU variant); not applied on its own. docs/deploy.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - pvc.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
