apiVersion: v1
kind: Namespace
metadata:
  name: stacklsh
  labels:
    app.kubernetes.io/part-of: stacklsh
