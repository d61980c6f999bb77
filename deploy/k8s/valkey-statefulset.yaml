# The history store: one Valkey (Redis-compatible) with its data on a PersistentVolume,
# so sessions survive a store restart. Replicas reach it as resworld-valkey-0.resworld-valkey.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: resworld-valkey
  labels:
    app.kubernetes.io/name: resworld-valkey
    app.kubernetes.io/component: store
spec:
  serviceName: resworld-valkey
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: resworld-valkey
      app.kubernetes.io/component: store
  template:
    metadata:
      labels:
        app.kubernetes.io/name: resworld-valkey
        app.kubernetes.io/component: store
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
      containers:
        - name: valkey
          image: valkey/valkey:8.0
          args: ["--appendonly", "yes", "--save", "", "--dir", "/data", "--maxmemory-policy", "noeviction"]
          ports:
            - name: valkey
              containerPort: 6379
              protocol: TCP
          readinessProbe:
            exec:
              command: ["valkey-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: valkey
            periodSeconds: 10
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
