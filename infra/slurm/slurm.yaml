# SLURMCluster arguments for `python -m deployments.slurm --config infra/slurm/slurm.yaml`
# (docs/operations.md, "On a cluster"). Every key under `cluster:` is a
# dask_jobqueue.SLURMCluster keyword argument; edit them for your cluster.
cluster:
  queue: gpu                      # partition (#SBATCH -p)
  account: egopressure            # #SBATCH -A
  cores: 8                        # CPU cores per job (#SBATCH --cpus-per-task)
  processes: 1                    # Dask worker processes per job: one per GPU
  memory: 32GB                    # per job (#SBATCH --mem)
  walltime: "08:00:00"            # #SBATCH -t; workers retire before it and the scheduler reschedules their tasks
  job_extra_directives:           # any further #SBATCH lines
    - "--gres=gpu:1"
  job_script_prologue:            # shell lines run before the worker starts
    - "module load cuda/12.4"
    - "source /shared/egopressure/.venv/bin/activate"
    - "export PREFECT_API_URL=http://lab-server:4200/api MLFLOW_TRACKING_URI=http://lab-server:5000"
  interface: ib0                  # network interface the workers reach the scheduler on
  local_directory: $TMPDIR        # node-local scratch for spilling
  log_directory: /shared/egopressure/slurm-logs
  worker_extra_args: ["--preload", "deployments.preload", "--resources", "GPU=1"]
  scheduler_options:
    port: 8786                    # fixed, so lab.yaml's runtime.dask_address does not change
    dashboard_address: ":8787"
