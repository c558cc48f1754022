---
# More pods when the pods are busy. A pod runs one inference at a time on both of its cores, so
# its CPU use is the share of the time it is inferring; past 60 % on average a pod is added
# (requests beyond a pod's queue of 8 are refused with 503 + Retry-After meanwhile).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: yolo3d
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: yolo3d
  # Two, so that one can be drained (pdb.yaml keeps one) or restarted while the other serves.
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
