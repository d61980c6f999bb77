# The replicas' ClusterIP Service: what the HTTPRoute and the Ingress send traffic to.
apiVersion: v1
kind: Service
metadata:
  name: resworld-serve
  labels:
    app.kubernetes.io/name: resworld-serve
    app.kubernetes.io/component: replica
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: resworld-serve
    app.kubernetes.io/component: replica
  ports:
    - name: http
      port: 80
      targetPort: 8000
      protocol: TCP
