# The history store: one Valkey (Redis-compatible). Memory only, by choice (docs/deploy.md,
# "Valkey: memory, eviction, persistence"): every session lives at most session_ttl_s idle,
# and a store that comes back empty is repaired by the replicas' sweepers.
# Replicas reach it as resworld-valkey-0.resworld-valkey, with the password of the Secret.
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
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: valkey
          image: docker.io/valkey/valkey:8.0
          command: ["valkey-server"]
          # maxmemory: the sizing in docs/deploy.md; the container limit leaves room for
          # allocator fragmentation and the client buffers of 64 MiB frames in flight
          args:
            - --requirepass
            - $(VALKEY_PASSWORD)
            - --maxmemory
            - 1gb
            - --maxmemory-policy
            - volatile-ttl
            - --save
            - ""
            - --appendonly
            - "no"
            - --dir
            - /data
          env:
            - name: VALKEY_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: resworld-valkey
                  key: VALKEY_PASSWORD
          ports:
            - name: valkey
              containerPort: 6379
              protocol: TCP
          readinessProbe:
            exec:
              command: ["sh", "-c", "valkey-cli --no-auth-warning -a \"$VALKEY_PASSWORD\" ping | grep -q PONG"]
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            tcpSocket:
              port: valkey
            periodSeconds: 10
          resources:
            requests:
              cpu: 500m
              memory: 1536Mi
            limits:
              memory: 1536Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        # nothing is persisted; the working directory must still be writable
        - name: data
          emptyDir:
            sizeLimit: 64Mi
