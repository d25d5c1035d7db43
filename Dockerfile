# The stacklsh image: one image for every process of the fleet (router, learners, hashers,
# gateway); the process is chosen by the arguments, e.g. `docker run stacklsh learner --help`.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # numba's JIT cache (cache=True kernels): site-packages is not writable by the user. Each
    # kernel is stamped with its package's modules (stacklsh/jit.py): after an upgrade the
    # volume's kernels are compiled anew, never served stale
    NUMBA_CACHE_DIR=/var/cache/stacklsh/numba \
    STACKLSH_STATE_DIR=/state

WORKDIR /src

# the dependencies first, in a layer of their own: a code change does not reinstall them
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

COPY . .
RUN pip install --no-cache-dir --no-deps . \
    && rm -rf /src/build /src/*.egg-info

# a non-root user, owning what it writes: the learners' state and the JIT cache
RUN useradd --system --uid 10001 --user-group --home-dir /home/stacklsh --create-home stacklsh \
    && mkdir -p /state "$NUMBA_CACHE_DIR" \
    && chown stacklsh:stacklsh /state "$NUMBA_CACHE_DIR"
USER 10001:10001
WORKDIR /home/stacklsh

# 7447: Zenoh (router); 8000: gateway HTTP and its /metrics; 9100: a worker's /metrics
EXPOSE 7447 8000 9100

ENTRYPOINT ["stacklsh"]
CMD ["--help"]
