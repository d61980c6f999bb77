# The exported model (manifest.json + three ONNX graphs), read by every replica.
# Fill it once with the output of `resworld export` (docs/deploy.md); the image's own
# baked-in /model serves when this volume is left out of the Deployment.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: resworld-model
  labels:
    app.kubernetes.io/name: resworld-serve
    app.kubernetes.io/component: model
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 1Gi
