# The learners: a StatefulSet per code shard (--shard i/2) and one for the context learner,
# each with its own volume for /state. Pods: learner-0-0, learner-1-0, learner-context-0,
# reached through the headless Service `learners` (learner-0-0.learners:9100 for Prometheus).
apiVersion: v1
kind: Service
metadata:
  name: learners
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: learner
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/component: learner
  ports:
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner-0
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: learner
    app.kubernetes.io/instance: learner-0
spec:
  serviceName: learners
  replicas: 1  # one process per shard: the shard is in the args
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/component: learner
      app.kubernetes.io/instance: learner-0
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: learner
        app.kubernetes.io/instance: learner-0
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 30  # the learner saves its state on SIGTERM
      containers:
        - name: learner
          image: stacklsh
          args: ["learner", "--shard", "0/2", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--state-dir", "/state", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
          ports:
            - name: metrics
              containerPort: 9100
          readinessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: numba-cache
              mountPath: /var/cache/stacklsh/numba
            - name: state
              mountPath: /state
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
              - key: learner.json5
                path: zenoh.json5
              - key: ca.pem
                path: ca.pem
              - key: client.pem
                path: client.pem
              - key: client-key.pem
                path: client-key.pem
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner-1
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: learner
    app.kubernetes.io/instance: learner-1
spec:
  serviceName: learners
  replicas: 1  # one process per shard: the shard is in the args
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/component: learner
      app.kubernetes.io/instance: learner-1
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: learner
        app.kubernetes.io/instance: learner-1
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 30  # the learner saves its state on SIGTERM
      containers:
        - name: learner
          image: stacklsh
          args: ["learner", "--shard", "1/2", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--state-dir", "/state", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
          ports:
            - name: metrics
              containerPort: 9100
          readinessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: numba-cache
              mountPath: /var/cache/stacklsh/numba
            - name: state
              mountPath: /state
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
              - key: learner.json5
                path: zenoh.json5
              - key: ca.pem
                path: ca.pem
              - key: client.pem
                path: client.pem
              - key: client-key.pem
                path: client-key.pem
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner-context
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: learner
    app.kubernetes.io/instance: learner-context
spec:
  serviceName: learners
  replicas: 1  # one process per shard: the shard is in the args
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/component: learner
      app.kubernetes.io/instance: learner-context
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: learner
        app.kubernetes.io/instance: learner-context
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 30  # the learner saves its state on SIGTERM
      containers:
        - name: learner
          image: stacklsh
          args: ["learner", "--role", "context", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--state-dir", "/state", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
          ports:
            - name: metrics
              containerPort: 9100
          readinessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: numba-cache
              mountPath: /var/cache/stacklsh/numba
            - name: state
              mountPath: /state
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
              - key: context.json5
                path: zenoh.json5
              - key: ca.pem
                path: ca.pem
              - key: client.pem
                path: client.pem
              - key: client-key.pem
                path: client-key.pem
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
