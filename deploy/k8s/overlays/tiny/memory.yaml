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
              value: "536870912"
          resources:
            requests:
              memory: 1280Mi
            limits:
              memory: 1280Mi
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
          args: ["--requirepass", "$(VALKEY_PASSWORD)", "--maxmemory", "1gb", "--maxmemory-policy", "volatile-ttl",
                 "--save", "", "--appendonly", "no", "--dir", "/data"]
          resources:
            requests:
              memory: 1536Mi
            limits:
              memory: 1536Mi
