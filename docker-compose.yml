# The whole fleet on one Docker host: `docker compose up --build` (deploy/README.md).
#
#   router-0, -1, -2  the Zenoh routers, meshed over TLS (each pair linked once); a host each
#                     in a fleet across hosts, three here so that the links between them are real
#   learner-0, -1     the code learners, in two shards (code % 2 == i); clients of router-0 and router-1
#   learner-context   the context (stacking) learner, a client of router-0
#   trainlog          the training log (SQLite on the trainlog-state volume): labelled clouds
#                     are acknowledged once committed there, and kept until every learner has
#                     them; a client of router-0
#   hasher-0, -1      the hashers: each takes half of the clouds (--member i/2); clients of router-2
#   gateway           HTTP on :8000 (/docs, /v1/classify, /v1/train, /metrics); a client of router-2
#   prometheus        :9090 (loopback), scrapes every process by service name
#   grafana           :3000 (loopback), the provisioned stacklsh dashboard
#   dask-scheduler,   a Dask cluster for surveys of many tiles (`stacklsh classify DIR --out DIR
#   dask-worker       --scheduler tcp://dask-scheduler:8786`), started with `--profile survey`:
#                     the same image, its ENTRYPOINT dask; the workers read and write the survey
#                     at /survey, the host folder $STACKLSH_SURVEY_DIR (default ./survey)
#
# Every stacklsh service runs the same image, built from the Dockerfile; `command` is the
# arguments of `stacklsh` (the image's ENTRYPOINT). The processes find each other by service
# name on the compose network: the clients connect to tls/router-N:7447, Prometheus scrapes
# gateway:8000 and <worker>:9100.
#
# The bus is closed and encrypted: the routers speak TLS only, with client certificates
# (mTLS), to each other and to their clients; they let in only the users of
# deploy/bus/credentials.txt and let each do only what its role does. Every service mounts
# its role's client config and the clients' certificate from deploy/bus/, every router its
# own config and certificate. Write that folder first (deploy/README.md):
#   stacklsh bus-credentials deploy/bus --mesh router-0,router-1,router-2 --alias localhost

x-stacklsh: &stacklsh
  build: .
  image: stacklsh:local
  restart: unless-stopped
  init: true
  stop_grace_period: 20s
  depends_on:
    router-0:
      condition: service_healthy
    router-1:
      condition: service_healthy
    router-2:
      condition: service_healthy

x-router: &router
  build: .
  image: stacklsh:local
  restart: unless-stopped
  init: true
  healthcheck:
    test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
    interval: 5s
    timeout: 3s
    retries: 12
    start_period: 5s

x-dask: &dask
  build: .
  image: stacklsh:local
  entrypoint: ["dask"]
  profiles: ["survey"]
  restart: unless-stopped
  init: true

services:
  router-0:
    <<: *router
    command: ["router", "--config", "/etc/stacklsh/bus/router.json5"]
    volumes:
      - ./deploy/bus/router-0.json5:/etc/stacklsh/bus/router.json5:ro
      - ./deploy/bus/credentials.txt:/etc/stacklsh/bus/credentials.txt:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/router-0.pem:/etc/stacklsh/bus/router-0.pem:ro
      - ./deploy/bus/router-0-key.pem:/etc/stacklsh/bus/router-0-key.pem:ro

  router-1:
    <<: *router
    command: ["router", "--config", "/etc/stacklsh/bus/router.json5"]
    volumes:
      - ./deploy/bus/router-1.json5:/etc/stacklsh/bus/router.json5:ro
      - ./deploy/bus/credentials.txt:/etc/stacklsh/bus/credentials.txt:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/router-1.pem:/etc/stacklsh/bus/router-1.pem:ro
      - ./deploy/bus/router-1-key.pem:/etc/stacklsh/bus/router-1-key.pem:ro

  router-2:
    <<: *router
    command: ["router", "--config", "/etc/stacklsh/bus/router.json5"]
    volumes:
      - ./deploy/bus/router-2.json5:/etc/stacklsh/bus/router.json5:ro
      - ./deploy/bus/credentials.txt:/etc/stacklsh/bus/credentials.txt:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/router-2.pem:/etc/stacklsh/bus/router-2.pem:ro
      - ./deploy/bus/router-2-key.pem:/etc/stacklsh/bus/router-2-key.pem:ro
    ports:
      # for `stacklsh publish-model model.slh --zenoh-config deploy/bus/operator.json5 --connect tls/localhost:7447` from this host
      # (the routers' certificates name localhost: bus-credentials --alias localhost)
      - "127.0.0.1:7447:7447"

  learner-0:
    <<: *stacklsh
    command: ["learner", "--connect", "tls/router-0:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--shard", "0/2", "--state-dir", "/state", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/learner.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro
      - learner-0-state:/state

  learner-1:
    <<: *stacklsh
    command: ["learner", "--connect", "tls/router-1:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--shard", "1/2", "--state-dir", "/state", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/learner.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro
      - learner-1-state:/state

  learner-context:
    <<: *stacklsh
    command: ["learner", "--role", "context", "--connect", "tls/router-0:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--state-dir", "/state", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/context.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro
      - learner-context-state:/state

  trainlog:
    <<: *stacklsh
    command: ["trainlog", "--connect", "tls/router-0:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--db", "/state/trainlog.sqlite", "--shards", "2", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/trainlog.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro
      - trainlog-state:/state

  hasher-0:
    <<: *stacklsh
    command: ["hasher", "--connect", "tls/router-2:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--member", "0/2", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/hasher.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro

  hasher-1:
    <<: *stacklsh
    command: ["hasher", "--connect", "tls/router-2:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--member", "1/2", "--metrics-port", "9100", "--metrics-host", "0.0.0.0"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/hasher.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro

  gateway:
    <<: *stacklsh
    command: ["gateway", "--connect", "tls/router-2:7447", "--zenoh-config", "/etc/stacklsh/bus/zenoh.json5",
              "--http", "0.0.0.0:8000"]
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      - ./deploy/bus/gateway.json5:/etc/stacklsh/bus/zenoh.json5:ro
      - ./deploy/bus/ca.pem:/etc/stacklsh/bus/ca.pem:ro
      - ./deploy/bus/client.pem:/etc/stacklsh/bus/client.pem:ro
      - ./deploy/bus/client-key.pem:/etc/stacklsh/bus/client-key.pem:ro
    environment:
      # guards POST /v1/train and POST /v1/classify; passed from the host's environment (unset: open, with a warning)
      - STACKLSH_API_TOKEN
      - STACKLSH_GATEWAY_GUARD_CLASSIFY=true
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 6
      start_period: 20s

  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus", "--storage.tsdb.retention.time=15d"]
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - gateway
      - hasher-0
      - hasher-1
      - learner-0
      - learner-1
      - learner-context
      - trainlog

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/stacklsh.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

  # `docker compose --profile survey up -d --scale dask-worker=N`, then a survey labelled from
  # any worker, which sees the tiles, the model and the output folder at the paths the others do:
  #   docker compose exec dask-worker stacklsh classify /survey/tiles --model /survey/model.slh \
  #     --out /survey/labelled --scheduler tcp://dask-scheduler:8786
  dask-scheduler:
    <<: *dask
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports:
      - "127.0.0.1:8786:8786"

  dask-worker:
    <<: *dask
    # one task at a time, each tile's labelling on NUMBA_NUM_THREADS cores: a worker a core
    # here, where the workers share one host
    command: ["worker", "tcp://dask-scheduler:8786", "--nthreads", "1", "--no-dashboard"]
    environment:
      - NUMBA_NUM_THREADS=1
    volumes:
      - numba-cache:/var/cache/stacklsh/numba
      # the survey: the tiles, the model and the output folder (writable by uid 10001)
      - ${STACKLSH_SURVEY_DIR:-./survey}:/survey
    depends_on:
      - dask-scheduler
    deploy:
      replicas: 2

volumes:
  # numba's JIT cache, shared by every worker: a kernel compiled once on this host is
  # loaded by every later process (a restart, a new worker) instead of compiled again
  numba-cache:
  learner-0-state:
  learner-1-state:
  learner-context-state:
  trainlog-state:
  prometheus-data:
  grafana-data:
