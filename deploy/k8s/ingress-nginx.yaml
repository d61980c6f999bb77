# The alternative to the Gateway for clusters that run ingress-nginx: the same routing
# key as `resworld fleet`'s nginx (docs/deploy.md): the X-Session-Id header, else the
# session_id query parameter. Apply one of the two entry points, not both, in production.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: resworld-serve
  annotations:
    nginx.ingress.kubernetes.io/upstream-hash-by: "$http_x_session_id$arg_session_id"
    nginx.ingress.kubernetes.io/proxy-body-size: "64m"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-next-upstream: "error timeout http_502 http_503 non_idempotent"
    nginx.ingress.kubernetes.io/proxy-next-upstream-tries: "3"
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
