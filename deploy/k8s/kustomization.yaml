---
# `kubectl apply -k deploy/k8s`: the service on the CPU image (the manifests are in base/).
# The GPU variant is the overlay gpu/: `kubectl apply -k deploy/k8s/gpu`. docs/deploy.md.
#
# The folder cannot be the base itself: kustomize refuses an overlay that lies inside its base
# (gpu/ -> ../ is a cycle for it), so both this file and gpu/ build base/.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
# Where the image comes from: newName is your registry's copy of `docker build -t yolo3d .`
images:
  - name: yolo3d
    newName: yolo3d
    newTag: latest
