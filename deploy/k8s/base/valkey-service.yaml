# Headless Service of the StatefulSet: gives the pod its stable DNS name.
apiVersion: v1
kind: Service
metadata:
  name: resworld-valkey
  labels:
    app.kubernetes.io/name: resworld-valkey
    app.kubernetes.io/component: store
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: resworld-valkey
    app.kubernetes.io/component: store
  ports:
    - name: valkey
      port: 6379
      targetPort: 6379
      protocol: TCP
