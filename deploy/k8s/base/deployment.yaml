# The replicas: `resworld serve` with the history store in Valkey. Any replica can
# serve any session (it loads a session it lacks from the store); the router keeps each
# session on one replica so its hot in-memory copy is used.
# The model is the one the image bakes into /model (Dockerfile); the official overlay
# runs the image built with the official model. Memory: overlays/*/ (docs/deploy.md).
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
      # preStop sleep (10 s: the proxies drop the endpoint) + the service's drain after
      # SIGTERM (drain_timeout_s, by default the 30 s request deadline + 5 s: requests in
      # progress finish, websockets get 1012 at once) + margin
      terminationGracePeriodSeconds: 50
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: DoNotSchedule
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: resworld-serve
              app.kubernetes.io/component: replica
          matchLabelKeys: ["pod-template-hash"]
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: resworld-serve
              app.kubernetes.io/component: replica
          matchLabelKeys: ["pod-template-hash"]
      containers:
        - name: serve
          image: registry.example.com/resworld/resworld-serve:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["resworld", "serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: RESWORLD_MODEL_DIR
              value: /model
            - name: RESWORLD_HOST
              value: 0.0.0.0
            - name: RESWORLD_PORT
              value: "8000"
            - name: RESWORLD_API_KEY
              valueFrom:
                secretKeyRef:
                  name: resworld-api-key
                  key: RESWORLD_API_KEY
            # the password travels inside the store URL; $(VALKEY_PASSWORD) is expanded by the kubelet
            - name: VALKEY_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: resworld-valkey
                  key: VALKEY_PASSWORD
            - name: RESWORLD_STORE_URL
              value: redis://:$(VALKEY_PASSWORD)@resworld-valkey-0.resworld-valkey:6379/0
            - name: RESWORLD_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RESWORLD_INTRA_OP_THREADS
              value: "2"
            - name: RESWORLD_MAX_BODY_BYTES
              value: "67108864"
            # memory = measured peak RSS at this batch size + the history cache budget x its
            # measured RSS per cached byte, plus 10 %: overlays/*/ and docs/deploy.md
            - name: RESWORLD_MAX_BATCH_SIZE
              value: "8"
            - name: RESWORLD_MAX_CACHED_BYTES
              value: "536870912"
            - name: RESWORLD_LOG_LEVEL
              value: info
          resources:
            requests:
              cpu: "2"
              memory: 1280Mi
            limits:
              memory: 1280Mi
          # /readyz turns 200 once the model is loaded and warmed up; /healthz answers as
          # soon as uvicorn does, before that, so it gates nothing here
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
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
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "10"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
