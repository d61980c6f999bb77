# Voluntary disruptions (node drains, cluster upgrades) take one replica at a time: its
# sessions move to the next replica on the ring, which loads them from the store.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: resworld-serve
  labels:
    app.kubernetes.io/name: resworld-serve
    app.kubernetes.io/component: replica
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: resworld-serve
      app.kubernetes.io/component: replica
