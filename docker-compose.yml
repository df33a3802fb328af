# The distributed runtime as containers, in secure mode: a one-shot service makes the run's
# credentials (a CA and one certificate per role, docs/security.md), then a Zenoh router that
# enforces the run's access control, the plant, three agents, the recorder and a coordinator
# (the launcher without children), all clients of the router over mutual TLS.
# `docker compose up` then `docker compose logs coordinator` for the summary; the run folder
# (summary, recording, figures, credentials) lands in ./runs/compose.
# The same topology runs on loopback in tests/test_processes.py::test_client_mode_through_a_router
# (plain) and tests/test_security.py (secure).
x-formation: &formation
  image: formation:latest
  build: .
  depends_on:
    router: {condition: service_started}
  volumes: ["./runs:/app/runs"]

services:
  credentials:
    <<: *formation
    depends_on: {}
    command: ["credentials", "create", "runs/compose/credentials", "--run-id", "compose",
              "--agents", "3", "--recorder", "--router", "--host", "router", "--reuse"]
  router:
    <<: *formation
    depends_on:
      credentials: {condition: service_completed_successfully}
    command: ["router", "tls/router:7447", "--credentials", "runs/compose/credentials"]
  plant:
    <<: *formation
    command: ["plant", "paper", "--run-id", "compose", "--router", "tls/router:7447",
              "--credentials", "runs/compose/credentials", "--publish-telemetry"]
  agent0:
    <<: *formation
    command: ["agent", "paper", "--id", "0", "--run-id", "compose", "--router", "tls/router:7447",
              "--credentials", "runs/compose/credentials", "--publish-telemetry"]
  agent1:
    <<: *formation
    command: ["agent", "paper", "--id", "1", "--run-id", "compose", "--router", "tls/router:7447",
              "--credentials", "runs/compose/credentials", "--publish-telemetry"]
  agent2:
    <<: *formation
    command: ["agent", "paper", "--id", "2", "--run-id", "compose", "--router", "tls/router:7447",
              "--credentials", "runs/compose/credentials", "--publish-telemetry"]
  recorder:
    <<: *formation
    command: ["record", "paper", "--run-id", "compose", "--router", "tls/router:7447",
              "--credentials", "runs/compose/credentials", "--out", "runs/compose/recording.rrd"]
  coordinator:
    <<: *formation
    depends_on:
      router: {condition: service_started}
      plant: {condition: service_started}
      agent0: {condition: service_started}
      agent1: {condition: service_started}
      agent2: {condition: service_started}
      recorder: {condition: service_started}
    command: ["run", "paper", "--attach", "--run-id", "compose", "--router", "tls/router:7447",
              "--credentials", "runs/compose/credentials", "--out", "runs/compose", "--replace"]
