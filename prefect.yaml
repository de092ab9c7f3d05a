# Work-pool deployments of SceneComplete: many machines, each running a Prefect worker.
# From the repository root (the checkout the workers run from, at the same path on every machine):
#
#   prefect work-pool create scenecomplete --type process
#   prefect deploy --all                               # the build step: crash automation + default dataset
#   prefect worker start --pool scenecomplete          # on every machine (GPU ones: SCENECOMPLETE_GPU_TAG=gpu-<host>)
#   prefect deployment run reconstruct-dataset/on-demand     # runs as written: the defaults below
#
# The defaults run anywhere: the classical profile, the generated scene at demo-output/input
# (written by the build step, or by `scenecomplete demo`), results under demo-output/results.
# Production runs pass their own: --param dataset_url=s3://datasets/graspnet
# --param out_url=s3://results/main --param storage_block=results (an S3Storage block, for the
# dataset and the results alike; see docs/storage.md) --param config='{"profile": "foundation"}'.
# Parameters mirror the pydantic models of deployments/parameters.py (tests/flows/test_deployments.py
# checks they validate). `python -m deployments.serve` serves the same flows from one process,
# under other names (local, local-nightly), so the two never overwrite each other.

name: scenecomplete
prefect-version: 3.9.8              # the version constraints.txt installs

build:
  - prefect.deployments.steps.run_shell_script:
      script: python -m deployments.setup
      stream_output: true
push: null
# No pull section: `prefect deploy` records the directory it ran in, and workers run from there.

definitions:
  job_variables: &job_variables
    env:
      PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"   # the crash automation marks a run silent for 90 s Crashed
  work_pool: &pool
    name: scenecomplete
    work_queue_name: default
    job_variables: *job_variables
  defaults: &defaults
    dataset_url: demo-output/input
    out_url: demo-output/results
    config: {profile: classical}

deployments:
  - name: on-demand
    description: Reconstruct every scene of a dataset that is not up to date.
    entrypoint: deployments/entrypoints.py:reconstruct_dataset
    tags: [scenecomplete]
    work_pool: *pool
    parameters:
      <<: *defaults
      max_in_flight: 16

  - name: on-demand-dask
    description: The same, its scenes fanned out over an existing Dask cluster.
    entrypoint: deployments/entrypoints.py:reconstruct_dataset
    tags: [scenecomplete, dask]
    work_pool:
      <<: *pool
      job_variables:
        env:
          PREFECT_FLOWS_HEARTBEAT_FREQUENCY: "30"
          SCENECOMPLETE_DASK_ADDRESS: tcp://dask-scheduler:8786
    parameters:
      <<: *defaults
      max_in_flight: 64

  - name: nightly
    description: Bring every scene up to date with the installed backends; only what a change invalidates recomputes.
    entrypoint: deployments/entrypoints.py:reprocess
    tags: [scenecomplete, nightly]
    work_pool: *pool
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true                # active after every deploy, whatever state it was left in
    concurrency_limit: 1            # a slow night never overlaps the next
    parameters:
      <<: *defaults
      max_in_flight: 16

  - name: benchmark
    description: Reconstruct and score the benchmark set beside the baselines.
    entrypoint: deployments/entrypoints.py:evaluate_dataset
    tags: [scenecomplete, evaluation]
    work_pool: *pool
    parameters:
      <<: *defaults
      out_url: demo-output/benchmark
      baselines: [partial, hull_extrude]
