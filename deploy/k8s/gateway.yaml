# The HTTP gateway. POST /v1/train and POST /v1/classify are guarded by the token in the
# Secret `stacklsh-api` (key `token`), which is not part of these manifests: create it first,
#   kubectl -n stacklsh create secret generic stacklsh-api --from-literal=token="$(openssl rand -hex 32)"
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gateway
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: gateway
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: gateway
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: gateway
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: gateway
          image: stacklsh
          args: ["gateway", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--http", "0.0.0.0:8000"]
          env:
            - name: STACKLSH_API_TOKEN
              valueFrom:
                secretKeyRef:
                  name: stacklsh-api
                  key: token
            - name: STACKLSH_GATEWAY_GUARD_CLASSIFY
              value: "true"
          ports:
            - name: http
              containerPort: 8000
          # /healthz, not /readyz: a fresh fleet has no model until it is trained over HTTP
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 20
            failureThreshold: 6
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: numba-cache
              mountPath: /var/cache/stacklsh/numba
            - name: bus
              mountPath: /etc/stacklsh/bus
              readOnly: true
      volumes:
        # numba's JIT cache: kept while the pod lives, so a restarted container loads the
        # kernels it compiled instead of compiling them again
        - name: numba-cache
          emptyDir: {}
        - name: bus
          secret:
            # `stacklsh bus-credentials --mesh`'s files (deploy/README.md): this role's client config and the clients' certificate
            secretName: stacklsh-bus
            defaultMode: 0440
            items:
              - key: gateway.json5
                path: zenoh.json5
              - key: ca.pem
                path: ca.pem
              - key: client.pem
                path: client.pem
              - key: client-key.pem
                path: client-key.pem
---
apiVersion: v1
kind: Service
metadata:
  name: gateway
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: gateway
spec:
  selector:
    app.kubernetes.io/component: gateway
  ports:
    - name: http
      port: 8000
      targetPort: http
