# SLURMCluster arguments for `python -m deployments.slurm --config infra/slurm/slurm.yaml`
# (docs/operations.md, "On a cluster"). Every key under `cluster:` is a
# dask_jobqueue.SLURMCluster keyword argument; edit them for your cluster.
cluster:
  queue: gpu                      # partition (#SBATCH -p)
  account: egopressure            # #SBATCH -A
  cores: 8                        # CPU cores per job (#SBATCH --cpus-per-task)
  processes: 1                    # Dask worker processes per job: one per GPU
  memory: 32GB                    # per job (#SBATCH --mem)
  walltime: "08:00:00"            # #SBATCH -t; workers get --lifetime 27600s --lifetime-stagger 300s from it
                                  # (retire 15-25 min before it; their tasks move), unless worker_extra_args sets them
  job_extra_directives:           # any further #SBATCH lines
    - "--gres=gpu:1"
  job_script_prologue:            # shell lines run before the worker starts
    - "module load cuda/12.4"
    - "source /shared/egopressure/.venv/bin/activate"
    - "export PREFECT_API_URL=http://lab-server:4200/api MLFLOW_TRACKING_URI=http://lab-server:5000"
  interface: ib0                  # network interface the workers reach the scheduler on
  local_directory: $TMPDIR        # node-local scratch for spilling
  log_directory: /shared/egopressure/slurm-logs
  security: true                  # TLS with temporary self-signed credentials (false: plain tcp://)
  # shared_temp_directory: /shared/...   # where the workers' copies go (0600, removed at close); default: log_directory
  worker_extra_args: ["--preload", "deployments.preload", "--resources", "GPU=1"]   # GPU=1: runtime.device cuda
  scheduler_options:
    port: 8786                    # fixed, so lab.yaml's runtime.dask_address does not change
    dashboard_address: ":8787"
