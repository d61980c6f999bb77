# The replicas: `resworld serve` with the history store in Valkey. Any replica can
# serve any session (it loads a session it lacks from the store); the router keeps each
# session on one replica so its hot in-memory copy is used.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: resworld-serve
  labels:
    app.kubernetes.io/name: resworld-serve
    app.kubernetes.io/component: replica
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: resworld-serve
      app.kubernetes.io/component: replica
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: resworld-serve
        app.kubernetes.io/component: replica
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: serve
          image: resworld-serve:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["resworld", "serve", "--model-dir", "/models/current", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: RESWORLD_STORE_URL
              value: redis://resworld-valkey-0.resworld-valkey:6379/0
            - name: RESWORLD_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RESWORLD_INTRA_OP_THREADS
              value: "2"
            - name: RESWORLD_MAX_BODY_BYTES
              value: "67108864"
            - name: RESWORLD_LOG_LEVEL
              value: info
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: model
              mountPath: /models/current
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: model
          persistentVolumeClaim:
            claimName: resworld-model
            readOnly: true
        - name: tmp
          emptyDir: {}
