# The Zenoh routers: three, meshed over TLS with client certificates (mTLS), each pair linked
# once (router-1 connects to router-0, router-2 to both). Each is a Deployment of one with its
# own Service (router-0:7447, ...), by which the others reach it; the Service `router` reaches
# any of them, and every client connects to it (tls/router:7447), so a client whose router is
# gone reconnects to another. Prefer spreading them over nodes (the anti-affinity below).
#
# The bus is closed: every file here comes from the Secret `stacklsh-bus`, which is not part
# of these manifests: create it first from the files of `stacklsh bus-credentials --mesh`
# (deploy/README.md),
#   stacklsh bus-credentials bus --mesh router-0,router-1,router-2
#   kubectl -n stacklsh create secret generic stacklsh-bus --from-file=bus/
# Each router mounts its own config (as router.json5), certificate and key, the CA's
# certificate and the dictionary; a router more: a Deployment and Service more here, its name
# in --mesh.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router-0
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
    app.kubernetes.io/instance: router-0
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: router
      app.kubernetes.io/instance: router-0
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: router
        app.kubernetes.io/instance: router-0
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/component: router
      containers:
        - name: router
          image: stacklsh
          args: ["router", "--config", "/etc/stacklsh/bus/router.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: bus
              mountPath: /etc/stacklsh/bus
              readOnly: true
      volumes:
        - name: bus
          secret:
            secretName: stacklsh-bus
            defaultMode: 0440
            items:
              - key: router-0.json5
                path: router.json5
              - key: credentials.txt
                path: credentials.txt
              - key: ca.pem
                path: ca.pem
              - key: router-0.pem
                path: router-0.pem
              - key: router-0-key.pem
                path: router-0-key.pem
---
apiVersion: v1
kind: Service
metadata:
  name: router-0
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
spec:
  selector:
    app.kubernetes.io/component: router
    app.kubernetes.io/instance: router-0
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router-1
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
    app.kubernetes.io/instance: router-1
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: router
      app.kubernetes.io/instance: router-1
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: router
        app.kubernetes.io/instance: router-1
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/component: router
      containers:
        - name: router
          image: stacklsh
          args: ["router", "--config", "/etc/stacklsh/bus/router.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: bus
              mountPath: /etc/stacklsh/bus
              readOnly: true
      volumes:
        - name: bus
          secret:
            secretName: stacklsh-bus
            defaultMode: 0440
            items:
              - key: router-1.json5
                path: router.json5
              - key: credentials.txt
                path: credentials.txt
              - key: ca.pem
                path: ca.pem
              - key: router-1.pem
                path: router-1.pem
              - key: router-1-key.pem
                path: router-1-key.pem
---
apiVersion: v1
kind: Service
metadata:
  name: router-1
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
spec:
  selector:
    app.kubernetes.io/component: router
    app.kubernetes.io/instance: router-1
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router-2
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
    app.kubernetes.io/instance: router-2
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: router
      app.kubernetes.io/instance: router-2
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: router
        app.kubernetes.io/instance: router-2
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/component: router
      containers:
        - name: router
          image: stacklsh
          args: ["router", "--config", "/etc/stacklsh/bus/router.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: bus
              mountPath: /etc/stacklsh/bus
              readOnly: true
      volumes:
        - name: bus
          secret:
            secretName: stacklsh-bus
            defaultMode: 0440
            items:
              - key: router-2.json5
                path: router.json5
              - key: credentials.txt
                path: credentials.txt
              - key: ca.pem
                path: ca.pem
              - key: router-2.pem
                path: router-2.pem
              - key: router-2-key.pem
                path: router-2-key.pem
---
apiVersion: v1
kind: Service
metadata:
  name: router-2
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
spec:
  selector:
    app.kubernetes.io/component: router
    app.kubernetes.io/instance: router-2
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
---
apiVersion: v1
kind: Service
metadata:
  name: router
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
spec:
  selector:
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
