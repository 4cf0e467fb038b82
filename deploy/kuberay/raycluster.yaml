# A long-lived, autoscaling Ray cluster for roilqr-dist on Kubernetes (KubeRay >= 1.1).
#
#   kubectl create secret generic roilqr-ray-auth --from-literal=auth_token="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/kuberay/raycluster.yaml
#   kubectl port-forward svc/roilqr-head-svc 8265:8265 &
#   export RAY_AUTH_MODE=token
#   export RAY_AUTH_TOKEN="$(kubectl get secret roilqr-ray-auth -o jsonpath='{.data.auth_token}' | base64 -d)"
#   roilqr submit allen_cahn --address http://127.0.0.1:8265 --set N=128 --wait
#
# Security: token authentication on every Ray container (RAY_AUTH_MODE=token, the
# token from the Secret roilqr-ray-auth, see auth-secret.yaml), including the
# autoscaler sidecar; the head Service is ClusterIP only -- reach the dashboard
# with `kubectl port-forward`, never a LoadBalancer or NodePort.
#
# Image: build deploy/Dockerfile (Ray 2.61 + roilqr-dist) and push it where the
# cluster can pull it, e.g.
#   docker build -f deploy/Dockerfile -t roilqr-dist:0.1.0 .
#   kind load docker-image roilqr-dist:0.1.0        # a local kind cluster
# and change `image:` below if you pushed it to a registry.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: roilqr
  labels:
    app.kubernetes.io/name: roilqr
spec:
  rayVersion: "2.61.0"
  # The Ray autoscaler runs as a sidecar of the head and adds or removes worker
  # pods between minReplicas and maxReplicas following the cluster's demand.
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
    imagePullPolicy: IfNotPresent
    env:
      - name: RAY_AUTH_MODE
        value: token
      - name: RAY_AUTH_TOKEN
        valueFrom:
          secretKeyRef:
            name: roilqr-ray-auth
            key: auth_token
    resources:
      requests:
        cpu: 250m
        memory: 512Mi
      limits:
        cpu: 500m
        memory: 512Mi
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      # The head schedules no rollouts: it runs the GCS, the dashboard, the autoscaler and the driver.
      num-cpus: "0"
      dashboard-host: "0.0.0.0"  # inside the pod network only (ClusterIP); the token guards it
    template:
      spec:
        containers:
          - name: ray-head
            image: roilqr-dist:0.1.0  # numba kernel cache pre-warmed in the image (NUMBA_CACHE_DIR, deploy/Dockerfile)
            imagePullPolicy: IfNotPresent
            # Object-store credentials for `--output s3://...` (the driver runs on the head and writes every
            # artifact): the keys of the Secret roilqr-store become env vars, e.g.
            #   kubectl create secret generic roilqr-store --from-literal=AWS_ACCESS_KEY_ID=... \
            #       --from-literal=AWS_SECRET_ACCESS_KEY=... [--from-literal=AWS_ENDPOINT_URL=http://minio.minio:9000]
            # optional: without the Secret the pod starts as before (IRSA / Workload Identity work without it).
            envFrom:
              - secretRef:
                  name: roilqr-store
                  optional: true
            env:
              - name: RAY_AUTH_MODE
                value: token
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef:
                    name: roilqr-ray-auth
                    key: auth_token
              - name: RAY_USAGE_STATS_ENABLED
                value: "0"
            ports:
              - containerPort: 6379
                name: gcs-server
              - containerPort: 8265
                name: dashboard
              - containerPort: 10001
                name: client
            resources:
              requests:
                cpu: "1"
                memory: 4Gi
              limits:
                cpu: "2"
                memory: 4Gi
            securityContext:
              allowPrivilegeEscalation: false
            volumeMounts:
              - name: dshm
                mountPath: /dev/shm
        volumes:
          - name: dshm  # Ray's object store lives in /dev/shm
            emptyDir:
              medium: Memory
              sizeLimit: 1Gi
  workerGroupSpecs:
    - groupName: cpu
      # At least one worker, so a run finds CPUs for its rollout pool when it starts.
      replicas: 1
      minReplicas: 1
      maxReplicas: 8
      rayStartParams: {}  # num-cpus comes from the container's CPU limit: 4 rollout workers per pod
      template:
        spec:
          containers:
            - name: ray-worker
              image: roilqr-dist:0.1.0  # numba kernel cache pre-warmed in the image (NUMBA_CACHE_DIR, deploy/Dockerfile)
              imagePullPolicy: IfNotPresent
              env:
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: roilqr-ray-auth
                      key: auth_token
                - name: RAY_USAGE_STATS_ENABLED
                  value: "0"
              resources:
                requests:
                  cpu: "4"
                  memory: 8Gi
                limits:
                  cpu: "4"
                  memory: 8Gi
              securityContext:
                allowPrivilegeEscalation: false
              volumeMounts:
                - name: dshm
                  mountPath: /dev/shm
          volumes:
            - name: dshm
              emptyDir:
                medium: Memory
                sizeLimit: 2Gi
