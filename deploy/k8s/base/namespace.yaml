# Every pod here must meet the Pod Security "restricted" profile.
apiVersion: v1
kind: Namespace
metadata:
  name: resworld
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/audit: restricted
