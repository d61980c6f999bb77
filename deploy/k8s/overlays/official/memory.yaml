apiVersion: apps/v1
kind: Deployment
metadata:
  name: resworld-serve
spec:
  template:
    spec:
      containers:
        - name: serve
          env:
            - name: RESWORLD_MAX_BATCH_SIZE
              value: "8"
            - name: RESWORLD_MAX_CACHED_BYTES
              value: "2147483648"
          resources:
            requests:
              memory: 6Gi
            limits:
              memory: 6Gi
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: resworld-valkey
spec:
  template:
    spec:
      containers:
        - name: valkey
          args: ["--requirepass", "$(VALKEY_PASSWORD)", "--maxmemory", "2gb", "--maxmemory-policy", "volatile-ttl",
                 "--save", "", "--appendonly", "no", "--dir", "/data"]
          resources:
            requests:
              memory: 3Gi
            limits:
              memory: 3Gi
