# Every path of the service to the replicas' Service; the session hashing is the
# BackendTrafficPolicy's (backendtrafficpolicy.yaml).
apiVersion: gateway.networking.k8s.io/v1
kind: HTTPRoute
metadata:
  name: resworld-serve
spec:
  parentRefs:
    - name: resworld
      sectionName: http
  rules:
    - matches:
        - path:
            type: PathPrefix
            value: /
      backendRefs:
        - name: resworld-serve
          port: 80
      timeouts:
        request: 60s
