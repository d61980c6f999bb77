# Two routes to the replicas' Service, because an Envoy Gateway consistent hash takes
# one kind of key per policy (backendtrafficpolicy.yaml):
#   resworld-serve           hashes the X-Session-Id header;
#   resworld-serve-by-query  takes the requests that carry ?session_id= (the viewer's
#                            watch stream, browsers: a browser's websocket cannot set
#                            headers) and hashes that query parameter.
# A request matching both goes to the second: Gateway API ranks a match with more query
# parameter matches first. In each route the websocket paths have their own rule with the
# route timeout off (streams idle between drives; the ClientTrafficPolicy bounds idling).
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
            value: /v1/sessions/
          headers:
            - name: Upgrade
              value: websocket
      backendRefs:
        - name: resworld-serve
          port: 80
      timeouts:
        request: 0s
    - matches:
        - path:
            type: PathPrefix
            value: /
      backendRefs:
        - name: resworld-serve
          port: 80
      # two whole attempts of the replicas' request deadline (30 s) + 5 s, as the fleet's router
      timeouts:
        request: 75s
---
apiVersion: gateway.networking.k8s.io/v1
kind: HTTPRoute
metadata:
  name: resworld-serve-by-query
spec:
  parentRefs:
    - name: resworld
      sectionName: http
  rules:
    - matches:
        - path:
            type: PathPrefix
            value: /v1/sessions/
          headers:
            - name: Upgrade
              value: websocket
          queryParams:
            - name: session_id
              type: RegularExpression
              value: ".+"
      backendRefs:
        - name: resworld-serve
          port: 80
      timeouts:
        request: 0s
    - matches:
        - path:
            type: PathPrefix
            value: /
          queryParams:
            - name: session_id
              type: RegularExpression
              value: ".+"
      backendRefs:
        - name: resworld-serve
          port: 80
      timeouts:
        request: 75s
