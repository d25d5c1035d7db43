# The Zenoh router and its config: router.json5 is deploy/zenoh/router.json5 verbatim (tests/deploy
# checks it); edit both together. The bus is closed: the router's credentials.txt and every
# client's config come from the Secret `stacklsh-bus`, which is not part of these manifests:
# create it first from the files of `stacklsh bus-credentials` (deploy/README.md),
#   stacklsh bus-credentials bus && kubectl -n stacklsh create secret generic stacklsh-bus --from-file=bus/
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
    /// The bus is closed: only the users of credentials.txt get in (user/password), and each
    /// may do only what its role does (access control, default deny, below). The roles' passwords
    /// are not here: `stacklsh bus-credentials deploy/bus` writes credentials.txt and a client
    /// config per role (deploy/README.md). The access control is `worker.closedbus.access_control`
    /// of the prefix `pcc`, what `stacklsh up --closed-bus` gives its own router (a test checks
    /// that they are the same); another prefix needs its own rules.
    ///
    /// One section is commented out: TLS (with client certificates: mTLS); deploy/README.md says
    /// how to turn it on. Lines that start with `// ` are settings to uncomment; lines that start
    /// with `///` are explanations and stay comments.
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

      /// A router connects to nobody here; in a mesh of routers (one per host) it names the
      /// others, and needs its own user, a connect certificate, a lease and a router policy too
      /// (deploy/README.md, "Several hosts").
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
          usrpwd: {
            /// One `user:password` per line: the clients allowed in, one user per role.
            dictionary_file: "/etc/stacklsh/bus/credentials.txt",
          },
        },
      },

      /// What each role may do (worker/closedbus.py says why each rule is there). ingress: what
      /// the role's session sends; egress: what the router sends it.
      access_control: {
        enabled: true,
        default_permission: "deny",
        rules: [
          {"id": "hasher-put-ingress", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/learn/*"]},
          {"id": "hasher-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/entry/*", "pcc/model/**", "pcc/scan/**"]},
          {"id": "hasher-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/log/entry/*", "pcc/model/**", "pcc/scan/**"]},
          {"id": "hasher-query-ingress", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/model/**"]},
          {"id": "hasher-query-egress", "messages": ["reply"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/model/**"]},
          {"id": "hasher-answer-ingress", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/status/hasher/*"]},
          {"id": "hasher-token-ingress", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/hasher/*"]},
          {"id": "hasher-watch-ingress", "messages": ["liveliness_query", "declare_liveliness_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/hasher/*", "pcc/alive/learner/*"]},
          {"id": "hasher-watch-egress", "messages": ["liveliness_token"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/alive/hasher/*", "pcc/alive/learner/*"]},
          {"id": "hasher-asked-egress", "messages": ["query"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/status/**"]},
          {"id": "learner-put-ingress", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/progress/*", "pcc/model/shard/*"]},
          {"id": "learner-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/learn/*", "pcc/model/bootstrap", "pcc/model/encoding"]},
          {"id": "learner-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/learn/*", "pcc/model/bootstrap", "pcc/model/encoding"]},
          {"id": "learner-query-ingress", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/model/encoding"]},
          {"id": "learner-query-egress", "messages": ["reply"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/model/encoding"]},
          {"id": "learner-answer-ingress", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/model/encoding", "pcc/model/shard/*", "pcc/status/learner/*"]},
          {"id": "learner-token-ingress", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/learner/*"]},
          {"id": "learner-asked-egress", "messages": ["query"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/model/**", "pcc/status/**"]},
          {"id": "context-put-ingress", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/progress/*", "pcc/model/context", "pcc/model/encoding"]},
          {"id": "context-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/learn/context", "pcc/model/bootstrap", "pcc/model/encoding"]},
          {"id": "context-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/learn/context", "pcc/model/bootstrap", "pcc/model/encoding"]},
          {"id": "context-query-ingress", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/model/encoding"]},
          {"id": "context-query-egress", "messages": ["reply"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/model/encoding"]},
          {"id": "context-answer-ingress", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/model/context", "pcc/model/encoding", "pcc/status/learner/*"]},
          {"id": "context-token-ingress", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/learner/*"]},
          {"id": "context-asked-egress", "messages": ["query"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/model/**", "pcc/status/**"]},
          {"id": "trainlog-put-ingress", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/entry/*"]},
          {"id": "trainlog-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/progress/*", "pcc/model/encoding", "pcc/train/**"]},
          {"id": "trainlog-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/log/progress/*", "pcc/model/encoding", "pcc/train/**"]},
          {"id": "trainlog-answer-ingress", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/status/trainlog/*"]},
          {"id": "trainlog-token-ingress", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/trainlog/*"]},
          {"id": "trainlog-asked-egress", "messages": ["query"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/log/**", "pcc/status/**"]},
          {"id": "gateway-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/model/**", "pcc/scan/**"]},
          {"id": "gateway-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/model/**", "pcc/scan/**"]},
          {"id": "gateway-query-ingress", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/model/**", "pcc/status/trainlog/*"]},
          {"id": "gateway-query-egress", "messages": ["reply"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/model/**", "pcc/status/trainlog/*"]},
          {"id": "gateway-answer-ingress", "messages": ["declare_queryable", "reply"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/status/gateway/*"]},
          {"id": "gateway-token-ingress", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/gateway/*"]},
          {"id": "gateway-watch-ingress", "messages": ["liveliness_query", "declare_liveliness_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/**"]},
          {"id": "gateway-watch-egress", "messages": ["liveliness_token"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/alive/**"]},
          {"id": "gateway-asked-egress", "messages": ["query"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/status/**"]},
          {"id": "client-put-ingress", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/scan/**", "pcc/train/**"]},
          {"id": "client-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/model/**"]},
          {"id": "client-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/model/**"]},
          {"id": "client-query-ingress", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/status/**"]},
          {"id": "client-query-egress", "messages": ["reply"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/status/**"]},
          {"id": "client-watch-ingress", "messages": ["liveliness_query", "declare_liveliness_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/**"]},
          {"id": "client-watch-egress", "messages": ["liveliness_token"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/alive/**"]},
          {"id": "operator-put-ingress", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/model/bootstrap", "pcc/scan/**", "pcc/train/**"]},
          {"id": "operator-subscribe-ingress", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/model/**"]},
          {"id": "operator-subscribe-egress", "messages": ["put"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/labels/**", "pcc/model/**"]},
          {"id": "operator-query-ingress", "messages": ["query"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/status/**"]},
          {"id": "operator-query-egress", "messages": ["reply"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/log/append/*", "pcc/status/**"]},
          {"id": "operator-watch-ingress", "messages": ["liveliness_query", "declare_liveliness_subscriber"], "flows": ["ingress"], "permission": "allow", "key_exprs": ["pcc/alive/**"]},
          {"id": "operator-watch-egress", "messages": ["liveliness_token"], "flows": ["egress"], "permission": "allow", "key_exprs": ["pcc/alive/**"]},
        ],
        /// A user's role is its name: the users of credentials.txt.
        subjects: [
          {"id": "hasher", "usernames": ["hasher"]},
          {"id": "learner", "usernames": ["learner"]},
          {"id": "context", "usernames": ["context"]},
          {"id": "trainlog", "usernames": ["trainlog"]},
          {"id": "gateway", "usernames": ["gateway"]},
          {"id": "client", "usernames": ["client"]},
          {"id": "operator", "usernames": ["operator"]},
        ],
        policies: [
          {"id": "hasher", "rules": ["hasher-put-ingress", "hasher-subscribe-ingress", "hasher-subscribe-egress", "hasher-query-ingress", "hasher-query-egress", "hasher-answer-ingress", "hasher-token-ingress", "hasher-watch-ingress", "hasher-watch-egress", "hasher-asked-egress"], "subjects": ["hasher"]},
          {"id": "learner", "rules": ["learner-put-ingress", "learner-subscribe-ingress", "learner-subscribe-egress", "learner-query-ingress", "learner-query-egress", "learner-answer-ingress", "learner-token-ingress", "learner-asked-egress"], "subjects": ["learner"]},
          {"id": "context", "rules": ["context-put-ingress", "context-subscribe-ingress", "context-subscribe-egress", "context-query-ingress", "context-query-egress", "context-answer-ingress", "context-token-ingress", "context-asked-egress"], "subjects": ["context"]},
          {"id": "trainlog", "rules": ["trainlog-put-ingress", "trainlog-subscribe-ingress", "trainlog-subscribe-egress", "trainlog-answer-ingress", "trainlog-token-ingress", "trainlog-asked-egress"], "subjects": ["trainlog"]},
          {"id": "gateway", "rules": ["gateway-subscribe-ingress", "gateway-subscribe-egress", "gateway-query-ingress", "gateway-query-egress", "gateway-answer-ingress", "gateway-token-ingress", "gateway-watch-ingress", "gateway-watch-egress", "gateway-asked-egress"], "subjects": ["gateway"]},
          {"id": "client", "rules": ["client-put-ingress", "client-subscribe-ingress", "client-subscribe-egress", "client-query-ingress", "client-query-egress", "client-watch-ingress", "client-watch-egress"], "subjects": ["client"]},
          {"id": "operator", "rules": ["operator-put-ingress", "operator-subscribe-ingress", "operator-subscribe-egress", "operator-query-ingress", "operator-query-egress", "operator-watch-ingress", "operator-watch-egress"], "subjects": ["operator"]},
        ],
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
            - name: bus
              mountPath: /etc/stacklsh/bus
              readOnly: true
      volumes:
        - name: zenoh
          configMap:
            name: zenoh
        - name: bus
          secret:
            secretName: stacklsh-bus
            defaultMode: 0440
            items:
              - key: credentials.txt
                path: credentials.txt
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
