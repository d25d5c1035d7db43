# A Dask cluster for surveys of many tiles, beside the fleet, from the same image (its
# ENTRYPOINT replaced by dask): a scheduler behind the Service dask-scheduler:8786 and workers
# that read the tiles and the model, and write the labelled tiles, on one shared volume (the
# claim stacklsh-survey, ReadWriteMany: NFS, CephFS, a cloud's file store) at /survey. A survey
# is labelled from any worker, which sees the files at the paths the others do:
#   kubectl -n stacklsh exec deploy/dask-worker -- stacklsh classify /survey/tiles \
#     --model /survey/model.slh --out /survey/labelled --scheduler tcp://dask-scheduler:8786
# More workers: kubectl -n stacklsh scale deploy/dask-worker --replicas N.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: stacklsh-survey
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: survey
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 200Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dask-scheduler
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: dask-scheduler
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: dask-scheduler
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: dask-scheduler
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: scheduler
          image: stacklsh
          command: ["dask"]
          args: ["scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
          ports:
            - name: dask
              containerPort: 8786
          readinessProbe:
            tcpSocket:
              port: dask
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: dask-scheduler
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: dask-scheduler
spec:
  selector:
    app.kubernetes.io/component: dask-scheduler
  ports:
    - name: dask
      port: 8786
      targetPort: dask
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dask-worker
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: dask-worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/component: dask-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: dask-worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: stacklsh
          command: ["dask"]
          # one task (one tile) at a time, labelled on the pod's cores (NUMBA_NUM_THREADS)
          args: ["worker", "tcp://dask-scheduler:8786", "--nthreads", "1", "--no-dashboard"]
          env:
            - name: NUMBA_NUM_THREADS
              value: "2"
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: numba-cache
              mountPath: /var/cache/stacklsh/numba
            - name: survey
              mountPath: /survey
      volumes:
        - name: numba-cache
          emptyDir: {}
        - name: survey
          persistentVolumeClaim:
            claimName: stacklsh-survey
