---
# A one-off pod that mounts the bundle volume read-write, to copy a bundle onto it with
# `kubectl cp` (docs/deploy.md). Not part of the kustomization; delete it once the bundle is in.
# It uses the service's image for its tar, sleep and Python (to verify the bundle), as the
# service's user, so the files it writes are the service's.
apiVersion: v1
kind: Pod
metadata:
  name: yolo3d-model-loader
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: model-loader
spec:
  automountServiceAccountToken: false
  enableServiceLinks: false
  restartPolicy: Never
  securityContext:
    runAsNonRoot: true
    runAsUser: 10001
    runAsGroup: 10001
    fsGroup: 10001
    seccompProfile:
      type: RuntimeDefault
  containers:
    - name: loader
      image: yolo3d:latest
      imagePullPolicy: IfNotPresent
      # Ends by itself after an hour.
      command: ["sleep", "3600"]
      resources:
        requests:
          cpu: 100m
          memory: 128Mi
        limits:
          cpu: "1"
          memory: 512Mi
      securityContext:
        allowPrivilegeEscalation: false
        readOnlyRootFilesystem: true
        runAsNonRoot: true
        capabilities:
          drop: ["ALL"]
      volumeMounts:
        - name: models
          mountPath: /models
  volumes:
    - name: models
      persistentVolumeClaim:
        claimName: yolo3d-models
