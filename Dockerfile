# The project's image: every service of docker-compose.yml runs `formation ...` from it.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY agents agents
COPY plant plant
COPY model model
COPY bus bus
COPY dashboards dashboards
COPY formation formation
COPY scenarios scenarios
# The hot modules compiled by mypyc (formation/compiled.py: the same results, about 3x faster
# than the sources; a container without the build runs the sources at that cost). The build
# lives in /app/build, so the install is editable (the checkout's layout); the compiler is
# needed only here and is removed in the same layer.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install --no-cache-dir -e ".[compiled]" \
    && python -m formation.compiled --if-needed \
    && apt-get purge -y gcc libc6-dev && apt-get autoremove -y \
    && rm -rf /var/lib/apt/lists/*
ENTRYPOINT ["formation"]
