---
# What the GPU variant changes in base/deployment.yaml (a strategic merge patch: the container
# and its env entries are merged by name; the rest of the Deployment stays as it is).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: yolo3d
spec:
  template:
    spec:
      # The label NVIDIA's GPU Feature Discovery (GPU Operator) puts on GPU nodes; and GPU
      # nodes are commonly tainted nvidia.com/gpu so that only pods asking for one land there.
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: yolo3d
          env:
            # A missing or unusable GPU is then an error at start-up (exit 2, one line), not
            # a pod that quietly serves on the CPU EP.
            - name: YOLO3D_PROVIDER
              value: cuda
          # The GPU through the NVIDIA device plugin. CPU: the voxelizer, decoding, NMS and
          # HTTP stay on the CPU. Memory: the CUDA and cuDNN libraries in the process; these
          # figures are estimates (no GPU run of the image has been measured).
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
              nvidia.com/gpu: 1
          # Creating the CUDA context and cuDNN's first graphs take longer than on the CPU:
          # up to 5 minutes before the port opens.
          startupProbe:
            failureThreshold: 150
