# Envoy Gateway, the client side of the Gateway: websocket streams idle between drives,
# so a stream (and its connection) may stay idle for an hour, as through the fleet's
# router (stream_timeout_s). No whole-request timeout here: a websocket's request never
# ends; plain requests are bounded by the HTTPRoute's timeouts. Envoy retries a request
# only while it still holds the whole body: the buffer is the service's max_body_bytes
# (64 MiB), as the fleet's nginx buffers bodies to retry them.
apiVersion: gateway.envoyproxy.io/v1alpha1
kind: ClientTrafficPolicy
metadata:
  name: resworld
spec:
  targetRefs:
    - group: gateway.networking.k8s.io
      kind: Gateway
      name: resworld
  timeout:
    http:
      streamIdleTimeout: 3600s
      idleTimeout: 3600s
  connection:
    bufferLimit: 64Mi
