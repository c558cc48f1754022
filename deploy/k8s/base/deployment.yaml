---
# The detection service, `yolo3d serve`, from the CPU image (Dockerfile target `cpu`).
# Every pod loads the model bundle itself and serves alone: the pods share nothing but the
# read-only bundle volume, so the HorizontalPodAutoscaler (hpa.yaml) can add and remove them
# freely. docs/deploy.md explains each choice; tests/test_k8s.py checks them against the code.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: yolo3d
  labels:
    app.kubernetes.io/name: yolo3d
    app.kubernetes.io/component: server
spec:
  # No `replicas`: the HorizontalPodAutoscaler owns the count, and a `kubectl apply` that set
  # one would reset it.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: yolo3d
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must be ready (model loaded and warmed up) before an old one goes.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: yolo3d
        app.kubernetes.io/component: server
      annotations:
        # For a Prometheus that discovers pods by these (a common convention, not a standard).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # The service never calls the Kubernetes API.
      automountServiceAccountToken: false
      # Without this, the Service named yolo3d would give every pod of the namespace the
      # docker-link variable YOLO3D_PORT=tcp://10.x.x.x:80, which the service reads as its
      # port setting and refuses (not an integer).
      enableServiceLinks: false
      # preStop's 5 s, then uvicorn's drain of the requests in flight (up to 30 s), then slack.
      terminationGracePeriodSeconds: 45
      securityContext:
        # The image's user: `USER 10001:10001` in the Dockerfile.
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: yolo3d
              app.kubernetes.io/component: server
      containers:
        - name: yolo3d
          # Rewritten by the kustomization's `images:` (your registry, the tag); the image's
          # ENTRYPOINT + CMD are `yolo3d serve`.
          image: yolo3d:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            # The image sets these two already; they are repeated so that the probes, the
            # Service and the settings visibly agree.
            - name: YOLO3D_HOST
              value: "0.0.0.0"
            - name: YOLO3D_PORT
              value: "8000"
            # The bundle folder on the read-only volume below (docs/deploy.md: how to put it
            # there). A new bundle goes in a new folder, and changing this rolls the pods.
            - name: YOLO3D_MODEL
              value: /models/default
            # onnxruntime's default is every core of the node, not the CPU limit below: on a
            # 64-core node that is 64 threads throttled to 2 cores. Keep it equal to the limit.
            - name: YOLO3D_THREADS
              value: "2"
            # /v1/* needs `Authorization: Bearer KEY`; the probes' routes stay open.
            - name: YOLO3D_API_KEY
              valueFrom:
                secretKeyRef:
                  name: yolo3d-api-key
                  key: api-key
          resources:
            # One inference at a time, on 2 threads (YOLO3D_THREADS); measured RSS 218-263 MB
            # on the CPU EP (docs/RELIABILITY.md). The limit adds room for the uploads admitted
            # at once (1 running + 8 queued, up to 64 MiB each, held twice while joined).
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          # The port opens only once the bundle is verified, loaded and warmed up (one worker):
          # until then nothing answers, and the liveness probe waits for this one.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # 200 once the model is loaded and warmed up, 503 before; traffic only when ready.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # The event loop answers while an inference runs (the pipeline is in a worker thread):
          # a /healthz that stops answering for 30 s is a hung process.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Let the endpoints and kube-proxy drop the pod before SIGTERM closes the listener.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            # The only place the service writes: multipart parts over 1 MB are spooled to a
            # temporary file (starlette), and so is a binary PLY upload (plyfile maps a file).
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: yolo3d-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
