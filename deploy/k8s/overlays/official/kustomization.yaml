# The official model (256 x 704 input), baked into an image of its own by the same
# Dockerfile (docs/deploy.md, "The image"):
#   docker build --build-arg MODEL_DIR=<its export, inside the build context> -t <registry>/resworld-serve:0.1.0-official .
# Memory from measured RSS (docs/deploy.md, "Memory per replica"): 2.86 GiB peak (batch 8,
# CPU arena off, the default at this size) + 1.27 x the 2 GiB history cache = 5.40 GiB,
# + 10 % -> 6 Gi. Valkey: 2 GiB maxmemory (about 110 official project sessions at 2 Hz).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: memory.yaml
  - path: startup.yaml
images:
  - name: registry.example.com/resworld/resworld-serve
    newTag: 0.1.0-official
