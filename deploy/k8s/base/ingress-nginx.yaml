# The alternative to the Gateway for clusters that run ingress-nginx. Routing key: the
# X-Session-Id header or the session_id query parameter; ingress-nginx hashes the
# concatenation of the two variables, which is the one that is set (a request carrying
# both, with the same id, hashes "<id><id>": send one). Apply one of the two entry points,
# not both, in production. Two Ingresses to one Service share one upstream, so they
# carry the same hash; they differ in their read timeouts (websockets idle, plain
# requests are bounded by the replicas' 30 s deadline).
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: resworld-serve
  annotations:
    nginx.ingress.kubernetes.io/upstream-hash-by: "$http_x_session_id$arg_session_id"
    nginx.ingress.kubernetes.io/proxy-body-size: "64m"
    nginx.ingress.kubernetes.io/proxy-connect-timeout: "2"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "35"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "35"
    nginx.ingress.kubernetes.io/proxy-next-upstream: "error timeout http_502 http_503 non_idempotent"
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
    nginx.ingress.kubernetes.io/proxy-next-upstream-timeout: "74"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: resworld-serve
                port:
                  number: 80
---
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: resworld-serve-streams
  annotations:
    nginx.ingress.kubernetes.io/upstream-hash-by: "$http_x_session_id$arg_session_id"
    nginx.ingress.kubernetes.io/proxy-body-size: "64m"
    nginx.ingress.kubernetes.io/proxy-connect-timeout: "2"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-next-upstream: "error timeout http_502 http_503 non_idempotent"
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
spec:
  ingressClassName: nginx
  rules:
    - http:
        paths:
          - path: /v1/sessions/
            pathType: Prefix
            backend:
              service:
                name: resworld-serve
                port:
                  number: 80
