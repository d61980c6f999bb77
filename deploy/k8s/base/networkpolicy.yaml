# Valkey takes connections from the serve pods only, and opens none.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: resworld-valkey
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: resworld-valkey
      app.kubernetes.io/component: store
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: resworld-serve
              app.kubernetes.io/component: replica
      ports:
        - protocol: TCP
          port: 6379
  egress: []
---
# The serve pods take HTTP from the entry points' proxies (Envoy Gateway runs its
# proxies in envoy-gateway-system, ingress-nginx in ingress-nginx; add the namespace of
# your Prometheus for /metrics), and reach only DNS and Valkey.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: resworld-serve
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: resworld-serve
      app.kubernetes.io/component: replica
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        - namespaceSelector:
            matchExpressions:
              - key: kubernetes.io/metadata.name
                operator: In
                values: ["envoy-gateway-system", "ingress-nginx"]
      ports:
        - protocol: TCP
          port: 8000
  egress:
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: resworld-valkey
              app.kubernetes.io/component: store
      ports:
        - protocol: TCP
          port: 6379
    - to:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: kube-system
          podSelector:
            matchLabels:
              k8s-app: kube-dns
      ports:
        - protocol: UDP
          port: 53
        - protocol: TCP
          port: 53
