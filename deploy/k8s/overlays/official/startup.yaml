# Loading and warming up the official model (batch 1, then batch 8 at about 3.5 s a
# frame on 2 cores) takes about a minute: up to 5 minutes before the kubelet gives up.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: resworld-serve
spec:
  template:
    spec:
      containers:
        - name: serve
          startupProbe:
            failureThreshold: 150
