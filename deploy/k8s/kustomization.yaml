# ResWorld Serve on Kubernetes: replicas behind a session-hashing Gateway (or ingress-nginx),
# history in a Valkey StatefulSet. Apply with: kubectl apply -k deploy/k8s  (docs/deploy.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: resworld
labels:
  - pairs:
      app.kubernetes.io/part-of: resworld-serve
    includeSelectors: false
resources:
  - namespace.yaml
  - model-pvc.yaml
  - deployment.yaml
  - service.yaml
  - valkey-statefulset.yaml
  - valkey-service.yaml
  - gateway.yaml
  - httproute.yaml
  - backendtrafficpolicy.yaml
  - ingress-nginx.yaml
