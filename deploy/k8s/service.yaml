# The service as a fleet of replicas behind one Service: robots stream gRPC to any pod
# (the receiving replica forwards each frame over Zenoh to the robot's owner), REST on
# any pod answers for the whole fleet.
#
# Secrets, made from `stereonav certs --out-dir certs --robots ... --hosts stereonav,...`
# and a TOKENS.toml:
#   kubectl create secret generic stereonav-certs --from-file=certs/server.pem \
#     --from-file=certs/server.key --from-file=certs/ca.pem --from-file=certs/zenoh-acl.json5
#   kubectl create secret generic stereonav-tokens --from-file=tokens.toml
apiVersion: v1
kind: ConfigMap
metadata:
  name: stereonav
  labels: {app.kubernetes.io/name: stereonav}
data:
  serve.toml: |
    [zenoh]
    # The router's lease (router.yaml): a crashed replica's robots move after at most
    # this long, milliseconds.
    lease_ms = 3000

    [fleet]
    state_query_timeout_ms = 1000
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: stereonav
  labels: {app.kubernetes.io/name: stereonav}
spec:
  replicas: 3
  selector:
    matchLabels: {app.kubernetes.io/name: stereonav}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 1, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: stereonav}
    spec:
      # SIGTERM: the replica publishes its robots' final states and leaves the fleet,
      # then finishes its frames (5 s grace inside the service).
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
      containers:
        - name: stereonav
          image: stereonav:latest
          args:
            - serve
            - --replica-id
            - $(POD_NAME)
            - --zenoh-mode
            - client
            - --zenoh-connect
            - tcp/zenoh-router:7447
            - --grpc-addr
            - 0.0.0.0:50051
            - --http-addr
            - 0.0.0.0:8080
            - --grpc-health-addr
            - 0.0.0.0:50052
            - --config
            - /etc/stereonav/config/serve.toml
            - --tokens
            - /etc/stereonav/tokens/tokens.toml
            - --tls-cert
            - /etc/stereonav/certs/server.pem
            - --tls-key
            - /etc/stereonav/certs/server.key
            - --client-ca
            - /etc/stereonav/certs/ca.pem
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
            - name: RUST_LOG
              value: info
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: http, containerPort: 8080, protocol: TCP}
            - {name: grpc-health, containerPort: 50052, protocol: TCP}
          readinessProbe:
            httpGet: {path: /readyz, port: 8080, scheme: HTTPS}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            # The native gRPC probe speaks no TLS: the plaintext health port.
            grpc: {port: 50052}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: config, mountPath: /etc/stereonav/config, readOnly: true}
            - {name: certs, mountPath: /etc/stereonav/certs, readOnly: true}
            - {name: tokens, mountPath: /etc/stereonav/tokens, readOnly: true}
      volumes:
        - name: config
          configMap: {name: stereonav}
        - name: certs
          secret: {secretName: stereonav-certs}
        - name: tokens
          secret: {secretName: stereonav-tokens}
---
apiVersion: v1
kind: Service
metadata:
  name: stereonav
  labels: {app.kubernetes.io/name: stereonav}
spec:
  selector: {app.kubernetes.io/name: stereonav}
  ports:
    - {name: grpc, port: 50051, targetPort: 50051, protocol: TCP}
    - {name: http, port: 8080, targetPort: 8080, protocol: TCP}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: stereonav
  labels: {app.kubernetes.io/name: stereonav}
spec:
  minAvailable: 2
  selector:
    matchLabels: {app.kubernetes.io/name: stereonav}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: stereonav
  labels: {app.kubernetes.io/name: stereonav}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: stereonav}
  minReplicas: 3
  maxReplicas: 12
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
