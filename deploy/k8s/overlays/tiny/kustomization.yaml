# The tiny model, baked into the image at /model. Memory from measured RSS (docs/deploy.md,
# "Memory per replica"): 317 MiB peak (tiny project, batch 8, arena on; warp: 260 MiB)
# + 1.27 x the 512 MiB history cache (RSS per cached byte, warp) = 967 MiB, + 10 % -> 1280 Mi.
# Valkey: 1 GiB maxmemory (1,059 tiny warp sessions at 2 Hz, docs/deploy.md "Sizing"), limit + 50 %.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: memory.yaml
