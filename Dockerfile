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
RUN pip install --no-cache-dir .
ENTRYPOINT ["formation"]
