# The fleet's Zenoh router: one zenohd with a memory storage for the robots' states
# (deploy/zenoh/router.json5, kept in sync by tests/deploy.rs). Replicas reach it as
# tcp/zenoh-router:7447.
apiVersion: v1
kind: ConfigMap
metadata:
  name: zenoh-router
  labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: stereonav}
data:
  router.json5: |
    {
      mode: "router",
      listen: { endpoints: ["tcp/0.0.0.0:7447"] },
      scouting: { multicast: { enabled: false } },
      transport: { link: { tx: { lease: 3000, keep_alive: 4 } } },
      plugins_loading: { enabled: true },
      plugins: {
        storage_manager: {
          storages: {
            stereonav_state: { key_expr: "stereonav/*/state", volume: { id: "memory" } },
          },
        },
      },
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh-router
  labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: stereonav}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: zenoh-router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: stereonav}
    spec:
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          args: ["-c", "/etc/zenoh/router.json5"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: 7447}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: 7447}
            periodSeconds: 10
          resources:
            requests: {cpu: 200m, memory: 64Mi}
            limits: {memory: 512Mi}
          volumeMounts:
            - {name: config, mountPath: /etc/zenoh, readOnly: true}
      volumes:
        - name: config
          configMap: {name: zenoh-router}
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh-router
  labels: {app.kubernetes.io/name: zenoh-router, app.kubernetes.io/part-of: stereonav}
spec:
  selector: {app.kubernetes.io/name: zenoh-router}
  ports:
    - {name: zenoh, port: 7447, targetPort: 7447, protocol: TCP}
