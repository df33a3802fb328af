# The sweep's Dask profile: a scheduler, workers and the sweep client, all from the
# formation image (Dockerfile). Runs are Dask tasks; a worker needs no files (each task
# carries its base scenario's text), the client writes the results into ./runs/sweeps.
#
#   docker compose -f docker-compose.sweep.yml up --scale worker=4 sweep
#   docker compose -f docker-compose.sweep.yml run --rm sweep \
#       sweep experiments/paper-claims.toml --scheduler tcp://scheduler:8786 --out runs/sweeps/paper-claims
#
# Workers on other machines join the same scheduler (port 8786 is published):
#   dask worker tcp://THIS_HOST:8786 --nworkers -1 --nthreads 1   (with formation installed)
# The same topology runs on loopback in
# tests/test_sweep.py::test_a_real_scheduler_and_two_workers_give_identical_digests.
x-formation: &formation
  image: formation:latest
  build: .

services:
  scheduler:
    <<: *formation
    entrypoint: ["dask", "scheduler"]
    command: ["--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports: ["8786:8786"]
  worker:
    <<: *formation
    depends_on: [scheduler]
    entrypoint: ["dask", "worker"]
    # one single-threaded process per core: runs are CPU-bound Python
    command: ["tcp://scheduler:8786", "--nworkers", "-1", "--nthreads", "1", "--no-dashboard",
              "--death-timeout", "60"]
  sweep:
    <<: *formation
    depends_on: [scheduler, worker]
    volumes: ["./runs:/app/runs", "./experiments:/app/experiments:ro"]
    command: ["sweep", "experiments/loss-delay.toml", "--scheduler", "tcp://scheduler:8786",
              "--out", "runs/sweeps/loss-delay"]
