# LESV scaled out on Kubernetes: N query replicas and a pool of workers sharing one
# PostgreSQL job queue, with volumes in an S3 bucket (or any S3-compatible server).
#   kubectl apply -f deploy/k8s/lesv-scaled.yaml
# after creating the secrets (deploy/README.md): lesv-tls, and lesv-store with the queue's
# URL and the bucket's credentials. PostgreSQL and the bucket are yours to run (a managed
# service, an operator); nothing here stores state but the servers' caches.
apiVersion: v1
kind: ConfigMap
metadata:
  name: lesv-scaled-config
  labels: {app: lesv}
data:
  lesv.toml: |
    [server]
    data = "/data"
    addr = "0.0.0.0:50051"
    [models]
    text_model = "/models/siglip2-g"
    image_model = "/models/c-radio-v3-g"
    [jobs]
    allow_roots = ["/inbox"]
    # job_queue comes from LESV_JOB_QUEUE (secret lesv-store), password included.
    job_lease_secs = 30.0
    [store]
    volume_store = "s3://lesv-volumes/prod"
    # s3_endpoint = "http://minio.storage:9000"   # an S3-compatible server instead of AWS
    # A query replica's local copies of the store's scenes (its emptyDir below).
    store_cache_bytes = 107374182400
    store_gc_grace_secs = 3600.0
    [auth]
    tokens_file = "/etc/lesv/tokens/tokens"
    [tls]
    tls_cert = "/etc/lesv/tls/tls.crt"
    tls_key = "/etc/lesv/tls/tls.key"
    [observability]
    log_format = "json"
    metrics_addr = "0.0.0.0:9464"
    metrics_require_token = true
---
apiVersion: v1
kind: Secret
metadata:
  name: lesv-store
  labels: {app: lesv}
type: Opaque
stringData:
  # Replace all three.
  LESV_JOB_QUEUE: postgres://lesv:replace-me@postgres.db:5432/lesv
  AWS_ACCESS_KEY_ID: replace-me
  AWS_SECRET_ACCESS_KEY: replace-me
  AWS_REGION: us-east-1
---
apiVersion: v1
kind: Secret
metadata:
  name: lesv-scaled-tokens
  labels: {app: lesv}
type: Opaque
stringData:
  tokens: |
    replace-me-with-a-real-token-0123456789
---
# Query replicas: stateless apart from their cache of the store's scenes. They take
# submissions into the shared queue but run no jobs (--no-workers).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lesv-query
  labels: {app: lesv, role: query}
spec:
  replicas: 3
  selector:
    matchLabels: {app: lesv, role: query}
  template:
    metadata:
      labels: {app: lesv, role: query}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: lesv
          image: lesv:latest
          args: ["serve", "--no-workers"]
          env:
            - name: LESV_CONFIG
              value: /etc/lesv/lesv.toml
            - name: LESV_CA_CERT
              value: /etc/lesv/tls/ca.crt
          envFrom:
            - secretRef: {name: lesv-store}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9464}
          readinessProbe:
            exec:
              command: ["lesv", "health", "--server", "https://127.0.0.1:50051"]
            periodSeconds: 5
          livenessProbe:
            exec:
              command: ["lesv", "health", "--server", "https://127.0.0.1:50051"]
            initialDelaySeconds: 30
            periodSeconds: 10
          resources:
            requests: {cpu: "2", memory: 8Gi}
            limits: {memory: 32Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - {name: cache, mountPath: /data}
            - {name: models, mountPath: /models, readOnly: true}
            - {name: config, mountPath: /etc/lesv/lesv.toml, subPath: lesv.toml, readOnly: true}
            - {name: tokens, mountPath: /etc/lesv/tokens, readOnly: true}
            - {name: tls, mountPath: /etc/lesv/tls, readOnly: true}
      volumes:
        - name: cache
          emptyDir: {sizeLimit: 120Gi}
        - name: models
          persistentVolumeClaim: {claimName: lesv-models}
        - name: config
          configMap: {name: lesv-scaled-config}
        - name: tokens
          secret: {secretName: lesv-scaled-tokens}
        - name: tls
          secret: {secretName: lesv-tls}
---
# Workers: claim jobs from the queue, fuse, upload each volume to the store. SIGTERM (a
# rollout, a scale-down) gives their running jobs back to the queue at once.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lesv-worker
  labels: {app: lesv, role: worker}
spec:
  replicas: 2
  selector:
    matchLabels: {app: lesv, role: worker}
  template:
    metadata:
      labels: {app: lesv, role: worker}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: worker
          image: lesv:latest
          args: ["worker", "--max-running-jobs", "1"]
          env:
            - name: LESV_CONFIG
              value: /etc/lesv/lesv.toml
          envFrom:
            - secretRef: {name: lesv-store}
          resources:
            requests: {cpu: "4", memory: 16Gi}
            limits: {memory: 48Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - {name: scratch, mountPath: /data}
            - {name: inbox, mountPath: /inbox, readOnly: true}
            - {name: models, mountPath: /models, readOnly: true}
            - {name: config, mountPath: /etc/lesv/lesv.toml, subPath: lesv.toml, readOnly: true}
      volumes:
        - name: scratch
          emptyDir: {sizeLimit: 200Gi}
        - name: inbox
          persistentVolumeClaim: {claimName: lesv-inbox}
        - name: models
          persistentVolumeClaim: {claimName: lesv-models}
        - name: config
          configMap: {name: lesv-scaled-config}
---
apiVersion: v1
kind: Service
metadata:
  name: lesv-query
  labels: {app: lesv}
spec:
  selector: {app: lesv, role: query}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: metrics, port: 9464, targetPort: metrics}
