# One roilqr run as a KubeRay RayJob: KubeRay creates a Ray cluster, submits the
# entrypoint once the cluster is ready, and deletes the cluster when the run ends.
#
#   kubectl create secret generic roilqr-ray-auth --from-literal=auth_token="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/kuberay/rayjob.yaml
#   kubectl get rayjob roilqr-allen-cahn -w                   # JOB STATUS: RUNNING -> SUCCEEDED
#   kubectl logs -f job/roilqr-allen-cahn                     # the run's progress (the submitter follows the logs)
#
# The results go to an object store (--output s3://BUCKET/PREFIX), so they outlive
# the cluster; the head reads the store's credentials from the optional Secret
# roilqr-store (see the head's envFrom).  Get them with
#   roilqr fetch s3://my-bucket/roilqr/allen-cahn ./allen-cahn
# A local --output would be on the head pod and go away with the cluster.
#
# Security as in raycluster.yaml: RAY_AUTH_MODE=token and the token from the
# Secret roilqr-ray-auth in every container (head, workers, autoscaler, submitter);
# the head Service is ClusterIP only.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: roilqr-allen-cahn
  labels:
    app.kubernetes.io/name: roilqr
spec:
  entrypoint: roilqr run allen_cahn --address auto --set N=128 --max-workers 32 --output s3://my-bucket/roilqr/allen-cahn
  # Extra Python packages or your own model (see deploy/README.md, "runtime_env"):
  # runtimeEnvYAML: |
  #   pip: ["my-pde-models==1.2"]
  #   env_vars: {OMP_NUM_THREADS: "1"}
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600     # keep the finished cluster 10 min for `kubectl logs`, then delete it
  activeDeadlineSeconds: 7200      # give up (and clean up) after 2 h
  backoffLimit: 0                  # a failed run is not retried on a fresh cluster
  submissionMode: K8sJobMode
  # The submitter (a Kubernetes Job running `ray job submit`) talks to the head, so it needs the token too.
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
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
          resources:
            requests:
              cpu: 200m
              memory: 256Mi
            limits:
              cpu: 500m
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
  rayClusterSpec:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true
    autoscalerOptions:
      upscalingMode: Default
      idleTimeoutSeconds: 120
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
            - name: dshm
              emptyDir:
                medium: Memory
                sizeLimit: 1Gi
    workerGroupSpecs:
      - groupName: cpu
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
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
