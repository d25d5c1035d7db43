# The hashers: two Deployments, each one member of two (--member i/2 takes the clouds with
# crc32(frame:seq) % 2 == i), each with a Service that Prometheus scrapes (hasher-i:9100).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hasher-0
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: hasher
    app.kubernetes.io/instance: hasher-0
spec:
  replicas: 1  # one process per member: the member is in the args
  selector:
    matchLabels:
      app.kubernetes.io/component: hasher
      app.kubernetes.io/instance: hasher-0
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: hasher
        app.kubernetes.io/instance: hasher-0
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: hasher
          image: stacklsh
          args: ["hasher", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--member", "0/2", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
          env:
            - name: NUMBA_NUM_THREADS
              value: "2"
          ports:
            - name: metrics
              containerPort: 9100
          readinessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: "1"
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
              - key: hasher.json5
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
  name: hasher-0
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: hasher
    app.kubernetes.io/instance: hasher-0
spec:
  selector:
    app.kubernetes.io/component: hasher
    app.kubernetes.io/instance: hasher-0
  ports:
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: hasher-1
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: hasher
    app.kubernetes.io/instance: hasher-1
spec:
  replicas: 1  # one process per member: the member is in the args
  selector:
    matchLabels:
      app.kubernetes.io/component: hasher
      app.kubernetes.io/instance: hasher-1
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: hasher
        app.kubernetes.io/instance: hasher-1
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: hasher
          image: stacklsh
          args: ["hasher", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--member", "1/2", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
          env:
            - name: NUMBA_NUM_THREADS
              value: "2"
          ports:
            - name: metrics
              containerPort: 9100
          readinessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: "1"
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
              - key: hasher.json5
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
  name: hasher-1
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: hasher
    app.kubernetes.io/instance: hasher-1
spec:
  selector:
    app.kubernetes.io/component: hasher
    app.kubernetes.io/instance: hasher-1
  ports:
    - name: metrics
      port: 9100
      targetPort: metrics
