# dam-live serve replicas. Each pod runs the same streams (the ConfigMap below);
# the Service spreads clients, and a balancer that routes by ?stream= (HAProxy:
# deploy/haproxy.cfg, or an ingress with consistent hashing on the stream
# argument) keeps each avatar on one pod.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dam-live-streams
data:
  streams.json: |
    {
      "fps": 60,
      "ws": "0.0.0.0:8765",
      "streams": [
        {"name": "alice", "outputs": ["ws"]},
        {"name": "bob", "outputs": ["ws"]}
      ]
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dam-live
  labels: {app: dam-live}
spec:
  replicas: 2
  selector:
    matchLabels: {app: dam-live}
  template:
    metadata:
      labels: {app: dam-live}
    spec:
      # SIGTERM drains: /readyz fails, the streams finish speaking (at most
      # --drain-timeout), clients are closed with 1012 and reconnect elsewhere.
      # The grace period must outlast the drain.
      terminationGracePeriodSeconds: 45
      containers:
        - name: dam-live
          # Build it from the repository: `python -m build`, then a Python image with
          # `pip install dam_live-*.whl` (see deploy/README.md).
          image: dam-live:latest
          # --instance defaults to the host name, which is the pod's name: the welcome says which pod.
          args: ["serve", "--config", "/etc/dam-live/streams.json", "--drain-timeout", "30"]
          env:
            - name: DAM_LIVE_TOKEN  # a WebSocket beyond loopback needs a token
              valueFrom:
                secretKeyRef: {name: dam-live-token, key: token}
          ports:
            - {name: ws, containerPort: 8765}
          readinessProbe:
            httpGet: {path: /readyz, port: ws}
            periodSeconds: 2
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: /healthz, port: ws}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            # One core holds about 2,000 avatars' kernels at 60 fps, fewer with outputs
            # (dam-live bench --live); requests are what the autoscaler measures against.
            requests: {cpu: "500m", memory: "256Mi"}
            limits: {cpu: "1", memory: "512Mi"}
          volumeMounts:
            - {name: streams, mountPath: /etc/dam-live}
      volumes:
        - name: streams
          configMap: {name: dam-live-streams}
