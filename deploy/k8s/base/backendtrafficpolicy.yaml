# Envoy Gateway, per route: consistent hashing on the session key (the header on one
# route, the query parameter on the other: httproute.yaml), so a session stays on one
# replica while the set of replicas is stable. Both routes reach the same endpoints with
# the same hash function over the key's value, so one id lands on one replica whichever
# way it arrives. A refused or reset connection, or a 502/503, is retried (a re-sent
# frame is an idempotent replay in the service); Envoy Gateway's retries skip the hosts
# already tried, which a consistent hash honours by moving on along its table
# (docs/deploy.md, "Retries"). A replica that fails connections three times in a row is
# left out for 5 s (passive health check), like the fleet router's max_fails/fail_timeout.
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
      triggers: ["connect-failure", "refused-stream", "reset", "retriable-status-codes"]
      httpStatusCodes: [502, 503]
    perRetry:
      timeout: 35s
      backOff:
        baseInterval: 100ms
        maxInterval: 1s
  timeout:
    tcp:
      connectTimeout: 2s
  healthCheck:
    passive:
      splitExternalLocalOriginErrors: true
      consecutiveLocalOriginFailures: 3
      interval: 2s
      baseEjectionTime: 5s
      maxEjectionPercent: 50
---
apiVersion: gateway.envoyproxy.io/v1alpha1
kind: BackendTrafficPolicy
metadata:
  name: resworld-serve-by-query
spec:
  targetRefs:
    - group: gateway.networking.k8s.io
      kind: HTTPRoute
      name: resworld-serve-by-query
  loadBalancer:
    type: ConsistentHash
    consistentHash:
      type: QueryParams
      queryParams:
        - name: session_id
  retry:
    numRetries: 2
    retryOn:
      triggers: ["connect-failure", "refused-stream", "reset", "retriable-status-codes"]
      httpStatusCodes: [502, 503]
    perRetry:
      timeout: 35s
      backOff:
        baseInterval: 100ms
        maxInterval: 1s
  timeout:
    tcp:
      connectTimeout: 2s
  healthCheck:
    passive:
      splitExternalLocalOriginErrors: true
      consecutiveLocalOriginFailures: 3
      interval: 2s
      baseEjectionTime: 5s
      maxEjectionPercent: 50
