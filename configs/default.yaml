# Default pipeline config. Generated from egopressure/config.py (`egopressure config --defaults > configs/default.yaml`); a test keeps them equal.
ingest:
  workers: 2
  compression: lzf
  gap_factor: 1.5
runtime:
  dask_address: null
  n_workers: 2
  threads_per_worker: 1
  processes: null
  mlflow_tracking_uri: null
  mlflow_experiment: egopressure
  device: auto
  torch_threads: null
  task_retries: 1
