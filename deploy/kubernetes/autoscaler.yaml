# More replicas when the pods' CPU (the frame clock's work) passes 60 % of their request.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dam-live
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dam-live
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 60}
  behavior:
    scaleDown:
      # A replica removed drains its avatars (they reconnect elsewhere): do it slowly.
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 120}
