# The entry point (Gateway API, implemented by Envoy Gateway: GatewayClass "eg").
apiVersion: gateway.networking.k8s.io/v1
kind: Gateway
metadata:
  name: resworld
spec:
  gatewayClassName: eg
  listeners:
    - name: http
      protocol: HTTP
      port: 80
      allowedRoutes:
        namespaces:
          from: Same
