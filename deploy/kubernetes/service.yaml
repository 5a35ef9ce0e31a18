apiVersion: v1
kind: Service
metadata:
  name: dam-live
  labels: {app: dam-live}
spec:
  selector: {app: dam-live}
  ports:
    - {name: ws, port: 8765, targetPort: ws}
