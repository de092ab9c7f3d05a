# Work-pool deployments of SceneComplete: many machines, each running a Prefect worker.
# From the repository root:
#
#   prefect work-pool create scenecomplete --type process
#   prefect concurrency-limit create gpu 1            # or one limit per GPU machine, see docs/orchestration.md
#   prefect deploy --prefect-file deployments/prefect.yaml --all
#   prefect worker start --pool scenecomplete          # on every machine (GPU ones: SCENECOMPLETE_GPU_TAG=gpu-<host>)
#
# Workers run flows from a checkout of this repository at $SCENECOMPLETE_CHECKOUT, installed in
# the worker's Python environment (pip install -e '.[dask]'). Parameters mirror the pydantic
# models of deployments/parameters.py (tests/flows/test_deployments.py checks they validate).

name: scenecomplete
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $SCENECOMPLETE_CHECKOUT }}"

definitions:
  work_pool: &pool
    name: scenecomplete
    work_queue_name: default
  storage: &storage
    out_url: s3://scenecomplete-results/main
    storage_block: results          # an S3Storage block: endpoint, region, key pair (never a parameter)

deployments:
  - name: on-demand
    description: Reconstruct every scene of a dataset that is not up to date.
    entrypoint: deployments/entrypoints.py:reconstruct_dataset
    tags: [scenecomplete]
    work_pool: *pool
    parameters:
      dataset_url: s3://scenecomplete-datasets/graspnet
      <<: *storage
      config: {profile: foundation}
      max_in_flight: 16

  - name: on-demand-dask
    description: The same, its scenes fanned out over an existing Dask cluster.
    entrypoint: deployments/entrypoints.py:reconstruct_dataset
    tags: [scenecomplete, dask]
    work_pool:
      <<: *pool
      job_variables:
        env:
          SCENECOMPLETE_DASK_ADDRESS: tcp://dask-scheduler:8786
    parameters:
      dataset_url: s3://scenecomplete-datasets/graspnet
      <<: *storage
      config: {profile: foundation}
      max_in_flight: 64

  - name: nightly
    description: Bring every scene up to date with the installed backends; only what a change invalidates recomputes.
    entrypoint: deployments/entrypoints.py:reprocess
    tags: [scenecomplete, nightly]
    work_pool: *pool
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    concurrency_limit: 1            # a slow night never overlaps the next
    parameters:
      dataset_url: s3://scenecomplete-datasets/graspnet
      <<: *storage
      config: {profile: foundation}
      max_in_flight: 16

  - name: benchmark
    description: Reconstruct and score the benchmark set beside the baselines.
    entrypoint: deployments/entrypoints.py:evaluate_dataset
    tags: [scenecomplete, evaluation]
    work_pool: *pool
    parameters:
      dataset_url: s3://scenecomplete-datasets/benchmark-v2
      out_url: s3://scenecomplete-results/benchmark-v2
      storage_block: results
      config: {profile: classical}
      baselines: [partial, hull_extrude]
