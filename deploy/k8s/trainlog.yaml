# The training log: one StatefulSet with its own volume for /state (the SQLite file, WAL mode).
# A labelled cloud is acknowledged once committed there, and kept until every learner has
# learned it. Pod trainlog-0, reached through the headless Service `trainlog`
# (trainlog-0.trainlog:9100 for Prometheus).
apiVersion: v1
kind: Service
metadata:
  name: trainlog
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: trainlog
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/component: trainlog
  ports:
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: trainlog
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: trainlog
spec:
  serviceName: trainlog
  replicas: 1  # one log: it numbers the entries
  selector:
    matchLabels:
      app.kubernetes.io/component: trainlog
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: trainlog
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 30
      containers:
        - name: trainlog
          image: stacklsh
          args: ["trainlog", "--connect", "tls/router:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5", "--db", "/state/trainlog.sqlite", "--shards", "2", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
          ports:
            - name: metrics
              containerPort: 9100
          readinessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 2Gi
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
              - key: trainlog.json5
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
            storage: 20Gi
