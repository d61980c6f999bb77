# ResWorld Serve on Kubernetes: replicas behind a session-hashing Gateway (or ingress-nginx),
# history in a Valkey StatefulSet. This base runs the tiny model the image bakes in;
# deploy it through an overlay: kubectl apply -k deploy/k8s/overlays/tiny (or .../official),
# after creating secrets/api-key.env and secrets/valkey.env here (docs/deploy.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: resworld
labels:
  - pairs:
      app.kubernetes.io/part-of: resworld-serve
    includeSelectors: false
resources:
  - namespace.yaml
  - deployment.yaml
  - pdb.yaml
  - service.yaml
  - networkpolicy.yaml
  - valkey-statefulset.yaml
  - valkey-service.yaml
  - gateway.yaml
  - httproute.yaml
  - backendtrafficpolicy.yaml
  - clienttrafficpolicy.yaml
  - ingress-nginx.yaml
secretGenerator:
  - name: resworld-api-key
    envs: [secrets/api-key.env]
  - name: resworld-valkey
    envs: [secrets/valkey.env]
# the registry and tag to pull: kustomize edit set image registry.example.com/resworld/resworld-serve=<registry>/resworld-serve:<tag>
images:
  - name: registry.example.com/resworld/resworld-serve
    newTag: "0.1.0"
  - name: docker.io/valkey/valkey
    newTag: "8.0"
