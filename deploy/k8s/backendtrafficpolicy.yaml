# Envoy Gateway: consistent hashing (ring hash) on X-Session-Id, so a session stays on
# one replica while the set of replicas is stable; a refused connection or a 503 is
# retried on another replica (a re-sent frame is an idempotent replay in the service).
apiVersion: gateway.envoyproxy.io/v1alpha1
kind: BackendTrafficPolicy
metadata:
  name: resworld-serve
spec:
  targetRefs:
    - group: gateway.networking.k8s.io
      kind: HTTPRoute
      name: resworld-serve
  loadBalancer:
    type: ConsistentHash
    consistentHash:
      type: Header
      header:
        name: X-Session-Id
  retry:
    numRetries: 2
    retryOn:
      triggers: ["connect-failure", "refused-stream", "retriable-status-codes"]
      httpStatusCodes: [502, 503]
