# LESV on Kubernetes: `kubectl apply -f deploy/k8s/lesv.yaml` after creating the secrets
# (see deploy/README.md). One replica: the job queue is a SQLite file on the volume.
apiVersion: v1
kind: ConfigMap
metadata:
  name: lesv-config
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
    allow_roots = ["/data/inbox"]
    [auth]
    tokens_file = "/etc/lesv/tokens/tokens"
    [tls]
    tls_cert = "/etc/lesv/tls/tls.crt"
    tls_key = "/etc/lesv/tls/tls.key"
    [observability]
    log_format = "json"
    metrics_addr = "0.0.0.0:9464"
    # Prometheus scrapes with one of lesv-tokens' tokens (bearer_token_file).
    metrics_require_token = true
---
apiVersion: v1
kind: Secret
metadata:
  name: lesv-tokens
  labels: {app: lesv}
type: Opaque
stringData:
  # Replace with real tokens (one per line, at least 16 characters): openssl rand -hex 32
  tokens: |
    replace-me-with-a-real-token-0123456789
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: lesv-data
  labels: {app: lesv}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 200Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lesv
  labels: {app: lesv}
spec:
  replicas: 1
  strategy:
    type: Recreate   # one writer of the job database at a time
  selector:
    matchLabels: {app: lesv}
  template:
    metadata:
      labels: {app: lesv}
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
          args: ["serve"]
          env:
            - name: LESV_CONFIG
              value: /etc/lesv/lesv.toml
            - name: LESV_CA_CERT
              value: /etc/lesv/tls/ca.crt
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9464}
          # The kubelet's own gRPC probe speaks plain text only, so the probes run the
          # health check over TLS from inside the container (it needs no token). The
          # certificate must name 127.0.0.1 or LESV_TLS_DOMAIN.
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
            - {name: data, mountPath: /data}
            - {name: models, mountPath: /models, readOnly: true}
            - {name: config, mountPath: /etc/lesv/lesv.toml, subPath: lesv.toml, readOnly: true}
            - {name: tokens, mountPath: /etc/lesv/tokens, readOnly: true}
            - {name: tls, mountPath: /etc/lesv/tls, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: lesv-data}
        - name: models
          persistentVolumeClaim: {claimName: lesv-models}
        - name: config
          configMap: {name: lesv-config}
        - name: tokens
          secret: {secretName: lesv-tokens}
        - name: tls
          secret: {secretName: lesv-tls}
---
apiVersion: v1
kind: Service
metadata:
  name: lesv
  labels: {app: lesv}
spec:
  selector: {app: lesv}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: metrics, port: 9464, targetPort: metrics}
