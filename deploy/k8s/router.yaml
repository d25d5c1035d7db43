# The Zenoh router and the Zenoh configs of the fleet: router.json5 and client.json5 are
# deploy/zenoh/*.json5 verbatim (tests/deploy checks it); edit both together.
apiVersion: v1
kind: ConfigMap
metadata:
  name: zenoh
  labels:
    app.kubernetes.io/part-of: stacklsh
data:
  router.json5: |
    /// The fleet's Zenoh router: `stacklsh router --config deploy/zenoh/router.json5`.
    ///
    /// Multicast and gossip scouting are off, so the router sends nothing to the LAN and learns
    /// nothing by chance: every client names the router in its own `--connect`.
    /// (`stacklsh router` turns multicast scouting off whatever this file says; `--listen`
    /// replaces the endpoints below.)
    ///
    /// Two sections are commented out: TLS (with client certificates: mTLS) and user/password
    /// authentication. deploy/README.md says how to turn them on. Lines that start with `// `
    /// are settings to uncomment; lines that start with `///` are explanations and stay comments.
    {
      mode: "router",

      listen: {
        endpoints: [
          /// Plain TCP. With TLS on, delete this line: a tls/ endpoint replaces the tcp/ one.
          "tcp/0.0.0.0:7447",
          // >>> tls
          // "tls/0.0.0.0:7447",
          // <<< tls
        ],
      },

      /// A router connects to nobody here; in a multi-host mesh, name the other routers.
      connect: {
        endpoints: [],
      },

      scouting: {
        multicast: {
          enabled: false,
        },
        gossip: {
          enabled: false,
        },
      },

      transport: {
        link: {
          // >>> tls
          // /// Accept only TLS (a plain tcp/ connection is refused).
          // protocols: ["tls"],
          // tls: {
          //   /// The CA that signed the clients' certificates (checked when enable_mtls is true).
          //   root_ca_certificate: "/etc/stacklsh/tls/ca.pem",
          //   /// The router's key and certificate. The certificate's subject alternative names
          //   /// must hold the host name the clients connect to (`router` in compose and k8s).
          //   listen_private_key: "/etc/stacklsh/tls/router-key.pem",
          //   listen_certificate: "/etc/stacklsh/tls/router.pem",
          //   /// mTLS: every client must present a certificate signed by root_ca_certificate.
          //   enable_mtls: true,
          // },
          // <<< tls
        },
        auth: {
          // >>> usrpwd
          // usrpwd: {
          //   /// The router's own credentials, used when it connects to another router.
          //   user: "router",
          //   password: "change-me",
          //   /// One `user:password` per line: the clients allowed in.
          //   dictionary_file: "/etc/stacklsh/zenoh/credentials.txt",
          // },
          // <<< usrpwd
        },
      },
    }
  client.json5: |
    /// A Zenoh client of the fleet (learner, hasher, gateway, publish-model):
    /// `stacklsh learner --zenoh-config deploy/zenoh/client.json5 --connect tcp/router:7447 ...`.
    ///
    /// Multicast and gossip scouting are off: the client finds the router by name only.
    /// `--connect` replaces the endpoints below (and always wins: the CLI falls back to
    /// $STACKLSH_CONNECT, then tcp/127.0.0.1:7447), so with TLS on pass `--connect tls/router:7447`.
    ///
    /// Two sections are commented out: TLS (with a client certificate: mTLS) and user/password
    /// authentication, the client side of those in router.json5. deploy/README.md says how to turn
    /// them on. Lines that start with `// ` are settings to uncomment; lines that start with `///`
    /// are explanations and stay comments.
    {
      mode: "client",

      connect: {
        endpoints: [
          /// Plain TCP. With TLS on, delete this line: a tls/ endpoint replaces the tcp/ one.
          "tcp/router:7447",
          // >>> tls
          // "tls/router:7447",
          // <<< tls
        ],
      },

      scouting: {
        multicast: {
          enabled: false,
        },
        gossip: {
          enabled: false,
        },
      },

      transport: {
        link: {
          // >>> tls
          // tls: {
          //   /// The CA that signed the router's certificate.
          //   root_ca_certificate: "/etc/stacklsh/tls/ca.pem",
          //   /// The router's certificate must name the host in the tls/ endpoint.
          //   verify_name_on_connect: true,
          //   /// mTLS: this client's key and certificate, signed by the same CA.
          //   enable_mtls: true,
          //   connect_private_key: "/etc/stacklsh/tls/client-key.pem",
          //   connect_certificate: "/etc/stacklsh/tls/client.pem",
          // },
          // <<< tls
        },
        auth: {
          // >>> usrpwd
          // usrpwd: {
          //   /// One of the `user:password` lines of the router's dictionary_file.
          //   user: "stacklsh",
          //   password: "change-me",
          // },
          // <<< usrpwd
        },
      },
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels:
    app.kubernetes.io/part-of: stacklsh
    app.kubernetes.io/component: router
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: stacklsh
        app.kubernetes.io/component: router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: router
          image: stacklsh
          args: ["router", "--config", "/etc/stacklsh/zenoh/router.json5"]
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
            - name: zenoh
              mountPath: /etc/stacklsh/zenoh
              readOnly: true
      volumes:
        - name: zenoh
          configMap:
            name: zenoh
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
