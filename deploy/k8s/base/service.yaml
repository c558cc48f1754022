---
# In-cluster address of the service: http://yolo3d.NAMESPACE.svc (port 80) -> the pods' port
# `http` (8000), ready pods only (the readiness probe, /readyz).
apiVersion: v1
kind: Service
metadata:
  name: yolo3d
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
