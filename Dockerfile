# The BRDPN belief service, CPU only. Build: docker build -t brdpn-service .
# Run:   docker run -d --name brdpn -p 7447:7447 -v brdpn-state:/var/lib/brdpn/state brdpn-service
# See docs/SERVICE.md (Zenoh config by mount or env, authentication, TLS, health check).
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1

# CPU build of torch first (pinned like the README), so nothing pulls a CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/brdpn
COPY pyproject.toml README.md LICENSE ./
COPY brdpn ./brdpn
COPY sim ./sim
COPY planner ./planner
COPY service ./service
COPY clients ./clients
# the default models (brdpn/models/*.safetensors) are package data: installed with the code
RUN pip install . \
    && useradd --system --uid 10001 --home-dir /var/lib/brdpn --shell /usr/sbin/nologin brdpn \
    && mkdir -p /var/lib/brdpn/state /etc/brdpn \
    && cp service/config/docker.json5 /etc/brdpn/zenoh.json5 \
    && chown -R brdpn:brdpn /var/lib/brdpn

USER brdpn
# (the model is the service's default, default-mixed: set BRDPN_MODEL, --model, or `model`
# in a --settings file to change it)
ENV BRDPN_STATE_DIR=/var/lib/brdpn/state \
    BRDPN_ZENOH_CONFIG=/etc/brdpn/zenoh.json5 \
    BRDPN_HEALTH_ARGS="--connect tcp/127.0.0.1:7447"
VOLUME ["/var/lib/brdpn/state"]
EXPOSE 7447

# health: a real `health` query over Zenoh to this container's own instance (its id is
# in the state directory's INSTANCE file), so that behind a router another instance
# cannot answer for it. Set BRDPN_HEALTH_ARGS to "--zenoh-config FILE" when the service
# needs credentials or TLS, and to "--connect tcp/<router>:7447" in client mode. Any
# failure exits 1 (Docker reserves 2; brdpn-client says 2 for bad input, 3 for no answer).
HEALTHCHECK --interval=30s --timeout=15s --start-period=60s --retries=3 \
    CMD brdpn-client --timeout 5 $BRDPN_HEALTH_ARGS --instance-of $BRDPN_STATE_DIR health || exit 1

ENTRYPOINT ["brdpn-service"]
CMD ["--no-untrained-fallback"]
