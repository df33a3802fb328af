# The distributed runtime as containers: a Zenoh router, the plant, three agents, the
# recorder and a coordinator (the launcher without children), all in client mode through
# the router. `docker compose up` then `docker compose logs coordinator` for the summary;
# the run folder (summary, recording, figures) lands in ./runs/compose.
# The same topology runs on loopback in tests/test_processes.py::test_client_mode_through_a_router.
x-formation: &formation
  image: formation:latest
  build: .
  depends_on: [router]
  volumes: ["./runs:/app/runs"]

services:
  router:
    <<: *formation
    depends_on: []
    command: ["router", "tcp/router:7447"]
  plant:
    <<: *formation
    command: ["plant", "paper", "--run-id", "compose", "--router", "tcp/router:7447",
              "--publish-telemetry"]
  agent0:
    <<: *formation
    command: ["agent", "paper", "--id", "0", "--run-id", "compose", "--router", "tcp/router:7447",
              "--publish-telemetry"]
  agent1:
    <<: *formation
    command: ["agent", "paper", "--id", "1", "--run-id", "compose", "--router", "tcp/router:7447",
              "--publish-telemetry"]
  agent2:
    <<: *formation
    command: ["agent", "paper", "--id", "2", "--run-id", "compose", "--router", "tcp/router:7447",
              "--publish-telemetry"]
  recorder:
    <<: *formation
    command: ["record", "paper", "--run-id", "compose", "--router", "tcp/router:7447",
              "--out", "runs/compose/recording.rrd"]
  coordinator:
    <<: *formation
    depends_on: [router, plant, agent0, agent1, agent2, recorder]
    command: ["run", "paper", "--attach", "--run-id", "compose", "--router", "tcp/router:7447",
              "--out", "runs/compose"]
